"""Figure 4: the running J of the paper's five codesign methods during training."""

from __future__ import annotations

import csv
from pathlib import Path

from . import store
from .plan import FIGURE4


def figure4(path: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    n = 0
    for name in FIGURE4:
        p = store.curve_path("L5-N5-M5", name)
        label = name
        shipped_run = store.RESULTS / "gca-L5-N5-M5-curve.csv"
        if not p.exists() and name == "gca" and shipped_run.exists():
            p, label = shipped_run, "gca (shipped actor's run)"
        if not p.exists():
            continue
        with open(p) as f:
            rows = list(csv.DictReader(f))
        ep = [int(r["episode"]) for r in rows]
        J = [float(r["running_J"]) for r in rows]
        ax.semilogy(ep, J, label=label)
        n += 1
    if not n:
        plt.close(fig)
        return None
    ax.set_xlabel("training episode")
    ax.set_ylabel("J per slot (running mean of training episodes)")
    ax.set_title("Figure 4: codesign methods during training, L5-N5-M5")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

