"""The result store: ``docs/results/table{2,3}.json``, one entry per scenario and row.

Written whole after every row (atomically, under an advisory lock: two reproductions may
write the same table); an entry made by the same command is a cache hit.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
from pathlib import Path

from sim.paths import RESULTS

from ..config import PREDATED
from .plan import Row


def table_path(table: int, suffix: str = ".json") -> Path:
    return RESULTS / f"table{table}{suffix}"


def curve_path(scenario: str, row: str) -> Path:
    """A row's learning curve, kept beside the tables (Figure 4 reads it from there)."""
    return RESULTS / "curves" / f"{scenario}-{row}.csv"


def load_table(table: int) -> dict:
    p = table_path(table)
    return json.loads(p.read_text()) if p.exists() else {}


def save_json(path: Path, data: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    tmp.replace(path)


@contextlib.contextmanager
def locked(path: Path):
    """An exclusive advisory lock beside ``path`` (reload, change one row, write)."""
    with open(path.with_suffix(".lock"), "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def cached(stores: list[dict], scenario: str, row: Row, command: str | None) -> dict | None:
    """A finished result of this row made by the same command, from any table."""
    for table in stores:
        e = table.get(scenario, {}).get(row.name)
        if e and e.get("status") in ("ok", "diverged", "not converged") and \
                e.get("command") == command:
            return e
    return None



def same_config(have: dict, want: dict, skip=("threads",)) -> bool:
    """Equal configurations; a field the stored one predates counts at the value runs had
    before it existed (``training.config.PREDATED``)."""
    return all(_stored(have.get(k, PREDATED.get(k))) == _stored(v) for k, v in want.items()
               if k not in skip)


def _stored(v):
    return list(v) if isinstance(v, tuple) else v
