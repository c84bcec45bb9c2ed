"""The edge-controller runtime: settings, policy runtime, per-plant controllers, the FastAPI
app and the zenoh front. Imports ``wncs`` only (no simulator, no torch)."""

__version__ = "0.1.0"
