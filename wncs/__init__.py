"""wncs."""
