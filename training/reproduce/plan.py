"""The plan of the reproduction: every row of Tables II and III and Figure 4.

A row is a policy evaluated by name, or a ``python -m training.train`` command with its
episode budget; the command is the row's identity (its run directory's hash and the key
of its stored result), so a command here must not change unless the row is to be rerun.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

from ..train import config_from_args, parse_args

EPISODES, SEED = 100, 0  # SPEC §2 evaluation
REFERENCE = "sa_aoi+sa_lqr"

GCA_V1 = ("--algo", "gca", "--preset", "improved", "--teacher", "auto", "--com-prior",
          "--voi-feature", "--bc-log", "--bc-pretrain-steps", "12000", "--bc-early-stop", "2000")
"""The earlier GCA command (teachers sa_aoi and voi); the Table II ablations change it."""
GCA = (*GCA_V1, "--teachers", "sa_aoi", "voi", "alt_aoi")
"""GCA-DRL as this project trains it (docs/training.md): warm start from the best of three
heuristics on held-out TRAIN episodes, the scheduling branch a correction of its matching
weights; with the alt_aoi teacher the control branch commands for the actuator set the
prior schedules, which the graph computes. Its config is the ``shipped`` preset's, the
defaults of ``TrainConfig`` (tests/test_reproduce.py); the command stays spelled out
because it is the row's identity."""
GCA_EPISODES = 2000
GCA_EPISODES_LARGE = 1200
"""Warm-started runs flatten early: at L10-N10-M10 the validation J of the prior-started
run moved by 1 % between episodes 1,120 and 3,000 (docs/training.md); scales with more
than 25 devices cost 2–4× as much per episode and train 1,200."""
BASELINE_EPISODES = 1500
"""DRL baselines train half the paper's 3,000 episodes (paper preset); their curves show
where they stand (docs/results/figure4.png)."""
BASELINE_EPISODES_SCALES = 400
"""Table III's DRL baselines at the scales other than L5-N5-M5: at L5-N5-M5 every one of
them had settled by episode 300 of 1,500 (vanilla-TD3 control diverged before episode 150,
single TD3 flat from episode 270, TD3 priority rising or oscillating from the start; the
curves in docs/results/curves/), and a scale costs up to 4× as much per episode."""


@dataclass(frozen=True)
class Row:
    """One row of a table: ``name`` (SPEC §3 policy or ablation name), ``label`` (the
    paper's wording), ``args`` (training.train arguments; empty: evaluated by name),
    ``episodes`` (training budget) and whether the paper has this row."""

    name: str
    label: str
    args: tuple = ()
    episodes: int = 0
    paper: bool = True

    @property
    def trained(self) -> bool:
        return bool(self.args)

    def command(self, scenario: str) -> list[str]:
        return ["python", "-m", "training.train", "--scenario", f"scenarios/{scenario}.json",
                *self.args, "--episodes", str(self.episodes), "--seed", "0"]

    def config(self, scenario: str, out: str = "x"):
        """The TrainConfig its command makes (the row's identity, field by field)."""
        return config_from_args(parse_args(self.command(scenario)[3:] + ["--out", str(out)]))

    def key(self, scenario: str) -> str:
        return hashlib.sha256(" ".join(self.command(scenario)).encode()).hexdigest()[:8]


SCHED_LABEL = {"random": "Random", "round_robin": "Round-robin", "persistent": "Persistent",
               "csi_greedy": "CSI-based greedy", "aoi_greedy": "AoI-based greedy"}


def _baseline(name: str, label: str, *args: str, episodes: int = BASELINE_EPISODES) -> Row:
    return Row(name, label, ("--preset", "paper", *args), episodes)


def _td3_prio(controller: str, label: str, episodes: int = BASELINE_EPISODES) -> Row:
    return _baseline(f"td3_prio+{controller.replace('td3', 'td3_ctrl')}", label,
                     "--algo", "td3_prio", "--controller", controller, episodes=episodes)


def _single(mapping: str, label: str, episodes: int = BASELINE_EPISODES) -> Row:
    return _baseline(f"single_td3_{mapping}", label, "--algo", "single_td3", "--mapping", mapping,
                     episodes=episodes)


def _gca(name: str = "gca", label: str = "GCA-DRL", *extra: str, paper: bool = True,
         episodes: int = GCA_EPISODES, base: tuple = GCA) -> Row:
    return Row(name, label, (*base, *extra), episodes, paper)


def _ablation(name: str, label: str, *extra: str) -> Row:
    """GCA_V1 plus one change: at L5-N5-M5 both GCA commands pick the voi teacher."""
    return _gca(name, label, *extra, paper=False, base=GCA_V1)


def devices(scenario: str) -> int:
    _, n, m = (int(p[1:]) for p in scenario.split("-"))
    return n + m


def _td3_ctrl(scheduler: str, layernorm: bool = False, episodes: int = BASELINE_EPISODES) -> Row:
    args = ["--algo", "td3_ctrl", "--scheduler", scheduler]
    if layernorm:
        args.append("--layernorm")
    return _baseline(f"{scheduler}+td3_ctrl",
                     f"{SCHED_LABEL[scheduler]} + Vanilla TD3{' (LayerNorm)' if layernorm else ''}",
                     *args, episodes=episodes)


def references() -> list[Row]:
    return [Row(REFERENCE, "Success-aware AoI + schedule-aware LQR (ours)", paper=False),
            Row("voi+sa_lqr", "Value of information + schedule-aware LQR (ours)", paper=False),
            Row("alt_aoi+sa_lqr", "Success-aware AoI, actuators taking turns + schedule-aware "
                "LQR (ours)", paper=False),
            Row("oracle", "No contention + LQR (floor)", paper=False)]


def table2_rows() -> list[Row]:
    rows = []
    for s in ("random", "round_robin", "persistent", "csi_greedy", "aoi_greedy"):
        rows += [Row(f"{s}+modified_lqr", f"{SCHED_LABEL[s]} + Modified LQR"),
                 Row(f"{s}+lqr", f"{SCHED_LABEL[s]} + Standard LQR"), _td3_ctrl(s)]
    rows += [_td3_prio("lqr", "TD3 (priority) + Standard LQR"),
             _td3_prio("modified_lqr", "TD3 (priority) + Modified LQR"),
             _td3_prio("td3", "TD3 (priority) + Vanilla TD3"),
             _single("round", "Single TD3 (rounded-off mapping)"),
             _single("thresh", "Single TD3 (threshold mapping)"),
             _single("prio", "Single TD3 (priority mapping)"),
             _gca()]
    rows += [_ablation("gca_v1", "GCA-DRL, teachers sa_aoi and voi (the ablations' base)"),
             _ablation("gca_no_layernorm", "GCA-DRL without LayerNorm", "--no-layernorm"),
             _ablation("gca_no_partial_gradient", "GCA-DRL without partial policy gradient",
                       "--no-partial-gradient"),
             _ablation("gca_kappa_gain", "GCA-DRL, κ = raw gain", "--knowledge", "gain"),
             _ablation("gca_kappa_log_gain", "GCA-DRL, κ = log-gain", "--knowledge", "log-gain"),
             _ablation("gca_kappa_none", "GCA-DRL, κ = none", "--knowledge", "none"),
             _ablation("gca_no_cascade", "GCA-DRL without cascade", "--no-cascade"),
             _ablation("gca_imitation_only", "GCA-DRL with the Q term off (imitation only)",
                       "--q-weight", "0")]
    return rows + references()


def table3_rows(scenario: str = "L5-N5-M5") -> list[Row]:
    """Table III's rows at one scale; the paper trains every DRL row with LayerNorm here."""
    ep = GCA_EPISODES if devices(scenario) <= 25 else GCA_EPISODES_LARGE
    bl = BASELINE_EPISODES if scenario == "L5-N5-M5" else BASELINE_EPISODES_SCALES
    return [Row("aoi_greedy+lqr", "AoI-based greedy + Standard LQR"),
            _td3_ctrl("aoi_greedy", layernorm=True, episodes=bl),
            _td3_prio("lqr", "TD3 (priority) + Standard LQR", episodes=bl),
            _td3_prio("td3", "TD3 (priority) + Vanilla TD3", episodes=bl),
            _single("prio", "Single TD3 (priority mapping)", episodes=bl),
            _gca(episodes=ep), *references()]


FIGURE4 = ("gca", "td3_prio+td3_ctrl", "single_td3_round", "single_td3_thresh", "single_td3_prio")
"""The paper's five codesign methods of Figure 4 (dual TD3 = TD3 priority + vanilla TD3)."""

TRAIN_ORDER = ("gca",)  # trained first: the rows the goals are about


def plan(table: int, scales) -> list[tuple[str, Row]]:
    if table == 2:
        return [("L5-N5-M5", r) for r in table2_rows()]
    return [(s, r) for s in scales for r in table3_rows(s)]

