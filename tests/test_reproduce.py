"""The reproduction driver: its plan, the row identity and cache, run states, rendering."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("torch")

from sim.paper import SCALES, TABLE2, TABLE3  # noqa: E402
from sim.paths import scenario_path  # noqa: E402
from training import reproduce as rp  # noqa: E402
from training.reproduce import plan, render, runner  # noqa: E402
from training.reproduce import store as results  # noqa: E402
from training.train import config_from_args, parse_args  # noqa: E402


def test_table2_plan_has_every_paper_row_the_ablations_and_the_references():
    names = [r.name for r in plan.table2_rows()]
    assert len(names) == len(set(names))
    assert set(TABLE2) <= set(names)
    for extra in ("gca_no_layernorm", "gca_no_partial_gradient", "gca_kappa_gain",
                  "gca_kappa_log_gain", "gca_kappa_none", "gca_no_cascade", "sa_aoi+sa_lqr",
                  "voi+sa_lqr", "alt_aoi+sa_lqr", "oracle", "gca_v1"):
        assert extra in names
    assert {r.name for r in plan.table2_rows() if r.paper} == set(TABLE2)
    # the ablations change the earlier GCA command, which they are shown beside (gca_v1)
    rows = {r.name: r for r in plan.table2_rows()}
    assert rows["gca_v1"].args == plan.GCA_V1 and rows["gca"].args == plan.GCA
    for name, r in rows.items():
        if name.startswith("gca_") and name != "gca_v1":
            assert r.args[:len(plan.GCA_V1)] == plan.GCA_V1 and r.args != plan.GCA


def test_table3_plan_covers_the_paper_rows_at_every_scale():
    rows = plan.table3_rows()
    assert {r.name for r in rows if r.paper} == set(TABLE3)
    assert len(plan.plan(3, SCALES)) == len(rows) * len(SCALES)
    assert all(len(v) == len(SCALES) for v in TABLE3.values())


def test_every_planned_command_parses_into_the_intended_config():
    for table in (2, 3):
        for s, r in plan.plan(table, ["L5-N5-M5"]):
            if not r.trained:
                continue
            cfg = config_from_args(parse_args(r.command(s)[3:] + ["--out", "x"]))
            assert cfg.episodes == r.episodes and cfg.scenario.endswith(f"{s}.json")
            if r.name.endswith("+td3_ctrl") and not r.name.startswith("td3_prio"):
                assert cfg.algo == "td3_ctrl" and cfg.scheduler == r.name.split("+")[0]
                # Table III trains every DRL row with LayerNorm, Table II's vanilla TD3 has none
                assert cfg.layernorm is (table == 3)
            if r.name == "gca_no_layernorm":
                assert cfg.layernorm is False
            if r.name.startswith("gca_kappa_"):
                assert cfg.knowledge == r.name[len("gca_kappa_"):].replace("_", "-")
            if r.name == "gca_no_cascade":
                assert cfg.cascade is False
            if r.name == "gca_no_partial_gradient":
                assert cfg.partial_gradient is False


def test_row_identity_is_its_command():
    a = plan._gca()
    assert a.key("L5-N5-M5") == plan._gca().key("L5-N5-M5")
    assert a.key("L5-N5-M5") != a.key("L10-N10-M10")
    b = plan._gca("gca_no_cascade", "x", "--no-cascade")
    assert a.key("L5-N5-M5") != b.key("L5-N5-M5")
    t2 = {r.name: r for r in plan.table2_rows()}
    t3 = {r.name: r for r in plan.table3_rows()}
    # shared rows share runs; the LayerNorm td3_ctrl row of Table III does not
    assert t2["td3_prio+lqr"].key("L5-N5-M5") == t3["td3_prio+lqr"].key("L5-N5-M5")
    assert t2["aoi_greedy+td3_ctrl"].key("L5-N5-M5") != t3["aoi_greedy+td3_ctrl"].key("L5-N5-M5")


def test_cache_hits_only_the_same_command():
    r = plan._gca()
    cmd = " ".join(r.command("L5-N5-M5"))
    store = {"L5-N5-M5": {"gca": {"J": 1.0, "status": "ok", "command": cmd}}}
    assert results.cached([store], "L5-N5-M5", r, cmd)["J"] == 1.0
    assert results.cached([store], "L5-N5-M5", r, cmd + " --no-cascade") is None
    assert results.cached([store], "L10-N10-M10", r, cmd) is None
    store["L5-N5-M5"]["gca"]["status"] = "pending"
    assert results.cached([store], "L5-N5-M5", r, cmd) is None


def test_run_states(tmp_path):
    s, r = "L5-N5-M5", plan._baseline("td3_prio+lqr", "x", "--algo", "td3_prio", "--controller",
                                    "lqr")
    out = tmp_path / "run"
    assert runner.run_state(out, r, s) == "new"
    out.mkdir()
    cfg = config_from_args(parse_args(r.command(s)[3:] + ["--out", str(out)]))
    (out / "config.json").write_text(json.dumps(cfg.to_dict()))
    assert runner.run_state(out, r, s) == "new"
    (out / "checkpoint.pt").write_bytes(b"x")
    assert runner.run_state(out, r, s) == "partial"
    (out / "train.log").write_text("training diverged: non-finite critic loss; stopped\n")
    assert runner.run_state(out, r, s) == "diverged"
    (out / "eval.json").write_text("{}")
    (out / "actor.onnx").write_bytes(b"x")
    assert runner.run_state(out, r, s) == "done"
    import fcntl

    with open(out / "run.lock", "w") as lock:  # a training process holds it
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert runner.run_state(out, r, s) == "running"
    assert runner.run_state(out, r, s) == "done"
    (out / "config.json").write_text(json.dumps({**cfg.to_dict(), "batch_size": 7}))
    assert runner.run_state(out, r, s) == "foreign"


def _entry(J, se=1.0, **kw):
    return {"J": J, "J_se": se, "J_true": J, "status": "ok",
            "parts": {"estimation": 1.0, "control": 2.0, "state": J - 3.0}, **kw}


def test_goal_lines_compare_with_the_best_other_paper_row_only():
    rows = plan.table3_rows()
    entries = {"aoi_greedy+lqr": _entry(1000.0), "td3_prio+lqr": _entry(300.0),
               "sa_aoi+sa_lqr": _entry(50.0), "oracle": _entry(10.0),
               "gca": _entry(150.0, **{"paired_vs_sa_aoi+sa_lqr":
                                       {"diff": 100.0, "diff_se": 5.0, "ratio": 3.0}})}
    text = "\n".join(render.goal_lines("L10-N10-M10", entries, rows))
    assert "0.500 × the best other paper row measured here (`td3_prio+lqr`" in text
    assert "goal ≤ 0.65: met" in text
    assert "goal < 1: missed" in text
    assert "Gap to the no-contention floor closed: 51.7 %" in text


def test_rendering_shows_missing_diverged_and_not_converged_rows():
    store = {"L5-N5-M5": {
        "gca": _entry(100.0, episodes_trained=3000, wall_s=600.0),
        "random+td3_ctrl": {"J": None, "status": "diverged", "episodes_trained": 576,
                            "last_running_J": 1e25, "command": "python -m training.train …"},
        "persistent+modified_lqr": {"J": None, "status": "not converged"},
        "td3_prio+lqr": _entry(6.4e9, episodes_trained=1504, wall_s=60.0),
        "aoi_greedy+lqr": _entry(2e6)}}  # a heuristic's blow-ups are not a training's
    md = render.render_table2(store)
    assert "diverged (episode 576)" in md and "not converged" in md and "not run yet" in md
    assert "3000 ep, 10.0 min" in md and "858.6" in md
    assert md.count(" ‡ |") == 1 and "6.4e+09 ± 1 ‡" in md and render.BLEW_UP_NOTE in md
    md3 = render.render_table3(store)
    assert md3.count("\n| `") == 2 * len(plan.table3_rows()) - sum(
        not r.trained for r in plan.table3_rows())


@pytest.mark.slow
def test_reproduce_trains_evaluates_caches_and_resumes_nothing_twice(tmp_path, monkeypatch):
    row = plan.Row("td3_prio+lqr", "TD3 (priority) + Standard LQR",
                 ("--preset", "paper", "--algo", "td3_prio", "--controller", "lqr",
                  "--n-envs", "2", "--learning-starts", "100", "--checkpoint-every", "2"), 2)
    monkeypatch.setattr(plan, "table2_rows", lambda: [row, plan.references()[0]])
    monkeypatch.setattr(results, "RESULTS", tmp_path / "results")
    monkeypatch.setattr(runner, "MODELS", tmp_path / "models")
    (tmp_path / "results").mkdir()
    runs = tmp_path / "runs"
    assert rp.reproduce(2, ["L5-N5-M5"], 1, True, None, runs, False, 1) == 0
    store = json.loads((tmp_path / "results" / "table2.json").read_text())
    e = store["L5-N5-M5"]["td3_prio+lqr"]
    assert e["status"] == "ok" and e["episodes_trained"] == 2 and e["J"] > 0
    assert e["command"] == " ".join(row.command("L5-N5-M5"))
    assert "paired_vs_sa_aoi+sa_lqr" in e
    assert (tmp_path / "results" / "curves" / "L5-N5-M5-td3_prio+lqr.csv").exists()
    assert "td3_prio+lqr" in (tmp_path / "results" / "table2.md").read_text()
    # a second call finds the row by its command and trains nothing
    run = runner.run_dir(runs, "L5-N5-M5", row)
    (run / "actor.onnx").unlink()
    assert rp.reproduce(2, ["L5-N5-M5"], 1, False, None, runs, False, 1) == 0
    assert not (run / "actor.onnx").exists()


def test_a_new_actor_is_shipped_only_when_it_beats_the_shipped_one(tmp_path, monkeypatch):
    from sim.paths import MODELS
    from wncs.scenario import load

    sc = load(scenario_path("L5-N5-M5"))
    model = MODELS / "gca-L5-N5-M5.onnx"
    monkeypatch.setattr(runner, "SHIP_EPISODES", 3)
    same = runner.ship_check(sc, model, model)  # paired on the same episodes: exactly 0
    assert same["diff"] == 0.0 and same["diff_se"] == 0.0 and same["episodes"] == 3
    new, dst = tmp_path / "new.onnx", tmp_path / "shipped.onnx"
    new.write_bytes(model.read_bytes())
    assert runner.ship_actor(sc, new, dst) == {"shipped": True}  # nothing shipped yet
    assert runner.ship_actor(sc, new, dst) == {"shipped": True}  # the same file: no check
    dst.write_bytes(b"an older actor")
    for diff, shipped in ((+1.0, False), (0.0, True)):
        monkeypatch.setattr(runner, "ship_check", lambda sc, a, b, d=diff: {"diff": d})
        e = runner.ship_actor(sc, new, dst)
        assert e["shipped"] is shipped and e["ship_check"] == {"diff": diff}
        assert (dst.read_bytes() == new.read_bytes()) is shipped
        dst.write_bytes(b"an older actor")


def test_the_gca_row_is_the_shipped_preset():
    from training.config import shipped

    for s in SCALES:
        r = next(r for r in plan.table3_rows(s) if r.name == "gca")
        assert r.config(s) == shipped(scenario=f"scenarios/{s}.json", episodes=r.episodes)


def test_paired_difference_known_answer_and_a_single_episode():
    import math

    import numpy as np

    from sim.evaluate import paired, summarise

    p = paired({"episode_J": [3.0, 5.0, 10.0]}, np.array([1.0, 2.0, 4.0]))
    assert p == pytest.approx({"ratio": 18 / 7, "diff": 11 / 3, "diff_se": math.sqrt(13) / 3})
    same = paired([4.0, 1.0], [4.0, 1.0])
    assert same["diff"] == 0.0 and same["diff_se"] == 0.0 and same["ratio"] == 1.0
    # one episode: the spread over episodes, hence the standard error, is undefined
    one = {k: np.array([[1.0, 3.0]]) for k in ("cost", "true_cost", "state", "estimation",
                                                 "control")}
    s = summarise(one)
    assert s["J"] == 2.0 and s["episode_J"] == [2.0] and math.isnan(s["J_se"])
    assert math.isnan(paired([2.0], [1.0])["diff_se"])
    with pytest.raises(ValueError, match="same episodes"):
        paired([1.0, 2.0], [1.0])


def test_table3_shows_the_rollout_reference_rows(tmp_path):
    assert render.rollout_lines(tmp_path) == []
    row = {"config": {"base": "voi+sa_lqr"}, "episodes": 300, "command": "python -m sim.rollout",
           "base": {"J": 99.5, "J_se": 13.4}, "rollout": {"J": 84.0, "J_se": 9.0},
           "paired": {"diff": -15.5, "diff_se": 5.0, "ratio": 0.844}, "decision_ms": 29.5}
    (tmp_path / "rollout-L5-N5-M5.json").write_text(json.dumps(row))
    lines = render.rollout_lines(tmp_path)
    body = [x for x in lines if x.startswith("| L5-N5-M5 |")]
    assert len(body) == 1 and "-15.50 ± 5.00" in body[0] and "| 0.844 |" in body[0]
    assert "| 300 |" in body[0] and "30 ms" in body[0]
