"""Where the shipped scenarios and models live (beside the packages in a checkout or image)."""

from __future__ import annotations

import os
from pathlib import Path

ROOT = Path(os.environ.get("WNCS_ROOT", Path(__file__).resolve().parents[1]))
SCENARIOS = ROOT / "scenarios"
MODELS = ROOT / "models"
RESULTS = ROOT / "docs" / "results"
DEFAULT_SCENARIO = "L5-N5-M5"
LOSS_RATES = MODELS / "loss_rates.json"


def default_scenario_path() -> Path:
    return SCENARIOS / f"{DEFAULT_SCENARIO}.json"


def scenario_path(name_or_path: str) -> Path:
    """A scenario file path from a path or a shipped scenario's name."""
    p = Path(name_or_path)
    if p.suffix == ".json" or p.exists():
        return p
    return SCENARIOS / f"{name_or_path}.json"
