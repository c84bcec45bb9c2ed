"""PNG of a harness run: state norm, true cost and latency over time (matplotlib, headless)."""

from __future__ import annotations

import numpy as np


def plot_run(runs, path, slot_ms: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for r in runs:
        t = np.arange(len(r.true_cost))
        ax[0].semilogy(t, np.maximum(r.state_norm, 1e-9), lw=0.7)
        ax[1].semilogy(t, np.maximum(r.true_cost, 1e-9), lw=0.7)
        if r.latency_ms:
            ax[2].plot(np.arange(len(r.latency_ms)), r.latency_ms, lw=0.5)
    ax[2].axhline(slot_ms, color="k", ls="--", lw=0.8, label="slot budget")
    ax[0].set_ylabel("‖x‖")
    ax[1].set_ylabel("true cost")
    ax[2].set_ylabel("latency ms")
    ax[2].set_xlabel("slot")
    ax[2].legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
