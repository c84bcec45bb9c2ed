"""training.refit: stored label chunks, their noise counts, and fits validated against the
warm start."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime")

from training import refit  # noqa: E402

MODEL = "models/gca-L10-N10-M10.onnx"  # the warm start of the runs (turns control)


@pytest.fixture(scope="module")
def labels(tmp_path_factory):
    """One chunk (chunk 1) of two expert-played L10 episodes from a cheap expert."""
    out = tmp_path_factory.mktemp("labels")
    assert refit.main(["labels", "--model", MODEL, "--horizon", "1",
                       "--futures", "2", "--chunk-size", "2", "--chunks", "1:1",
                       "--out", str(out)]) == 0
    return out


def test_labels_chunk_round_trip_and_resume(labels, monkeypatch):
    path = labels / "chunk001.npz"
    assert sorted(p.name for p in labels.iterdir()) == ["chunk001.npz"]  # no temporary left
    data = refit.load_labels(labels, [1])
    assert set(data) == set(refit.LABEL_KEYS)
    assert len(data["gain"]) == 2 * 100 and data["expert"].dtype == bool
    np.testing.assert_array_equal(data["gain"], np.load(path)["gain"])
    seen = []
    monkeypatch.setattr(refit, "collect", lambda *a, **k: seen.append(a[5]) or dict(data))
    refit.main(["labels", "--model", MODEL, "--chunk-size", "2", "--chunks", "0:2",
                "--out", str(labels)])
    assert len(seen) == 1  # chunk 1 is there and skipped
    np.testing.assert_array_equal(seen[0], refit.LABEL_EPISODE0 + np.arange(2))
    refit.main(["labels", "--model", MODEL, "--chunk-size", "5", "--chunks", "3:1",
                "--out", str(labels)])
    np.testing.assert_array_equal(seen[1], refit.LABEL_EPISODE0 + 15 + np.arange(5))
    assert refit.parse_chunks("0:2,8:3") == [0, 1, 8, 9, 10]


def test_noise_counts_known_answer():
    # two slots; column 0 is the anchor (left out); z of the others:
    # slot 0: -3.5, -1.5, +0.5, +2.5 ; slot 1: -2.5, +0.2, padding, se 0
    diff = np.array([[0.0, -7.0, -3.0, 1.0, 5.0], [0.0, -5.0, 0.2, np.inf, 1.0]])
    se = np.array([[0.0, 2.0, 2.0, 2.0, 2.0], [0.0, 2.0, 1.0, 0.0, 0.0]])
    c = refit.candidate_noise(diff, se)
    assert c["candidates"] == 6 and c["per_slot"] == 3.0
    assert c["below_-2se"] == 2 / 6 and c["above_2se"] == 1 / 6 and c["within_1se"] == 2 / 6
    assert c["best_below_-2se"] == 1.0 and c["best_below_-3se"] == 0.5
    p2 = 0.5 * math.erfc(2 / math.sqrt(2))
    assert c["best_below_-2se_by_chance"] == pytest.approx(
        (1 - (1 - p2) ** 4 + 1 - (1 - p2) ** 2) / 2)
    ok = np.ones((1, 18), dtype=bool)
    assert refit.chance_best_below(ok, 2.0) == pytest.approx(0.339, abs=1e-3)
    assert refit.chance_best_below(ok, 3.0) == pytest.approx(0.024, abs=1e-3)
    d = refit.decision_noise({"gain": np.array([5.0, 3.0, 1.0, 0.0, 2.0]),
                              "gain_se": np.array([1.0, 1.0, 1.0, 0.0, 0.0])})
    assert (d["beyond_2se"], d["beyond_3se"], d["beyond_4se"]) == (2, 2, 1)
    assert d["changed"] == 0.8 and d["changed_0se"] == 0.2


def fit_json(labels, tmp_path, name, *extra):
    out = tmp_path / f"{name}.json"
    assert refit.main(["fit", "--model", MODEL, "--labels", str(labels), "--out", str(out),
                       "--lr", "1e-3", "--batch", "32", "--judge-episodes", "4", *extra]) == 0
    return json.loads(out.read_text())["results"]


def test_a_fit_of_no_steps_is_the_warm_start(labels, tmp_path):
    r = fit_json(labels, tmp_path, "zero", "--target", "proximal", "--min-z", "1",
                 "--steps", "0")
    assert [(x["steps"], x["fresh_paired"], x["fresh_paired_se"]) for x in r] == [(0, 0.0, 0.0)]


@pytest.mark.parametrize("target", ["proximal", "hinge"])
def test_a_fit_is_a_function_of_its_seed(labels, tmp_path, target):
    args = ("--target", target, "--steps", "3", "--hold-out", "1", "--episodes", "2")
    a = fit_json(labels, tmp_path, "a", *args, "--seed", "4")
    b = fit_json(labels, tmp_path, "b", *args, "--seed", "4")
    c = fit_json(labels, tmp_path, "c", *args, "--seed", "5")
    assert a == b and a != c
    assert 0.0 <= a[0]["agree_held_out"] <= 1.0


def test_the_fresh_judge_is_no_other_stream_of_episodes():
    from training.config import JUDGES, SELECTION_EPISODE0, STATS_EPISODE0, VAL_EPISODE0
    from training.distil import DISTIL_EPISODE0

    first, count = JUDGES["fresh"]
    others = [0, VAL_EPISODE0, STATS_EPISODE0, SELECTION_EPISODE0, DISTIL_EPISODE0,
              refit.LABEL_EPISODE0]  # each stream uses fewer than a million ids
    assert all(first >= s + 1_000_000 for s in others) and count == 1000
    assert JUDGES["val"] == (VAL_EPISODE0, 100)


def test_a_fit_is_judged_on_each_set_named(labels, tmp_path):
    r = fit_json(labels, tmp_path, "both", "--target", "proximal", "--steps", "0",
                 "--judge", "val,fresh")
    assert r[0]["val_paired"] == 0.0 and r[0]["fresh_paired"] == 0.0
    assert r[0]["val_J"] != r[0]["fresh_J"]  # other episodes
    with pytest.raises(SystemExit, match="--judge"):
        fit_json(labels, tmp_path, "bad", "--target", "proximal", "--steps", "0",
                 "--judge", "val,eval")


def test_judging_a_run_whose_actors_are_the_warm_start_gives_zero(tmp_path):
    warm = refit.warm_start(MODEL)[0]
    sd = warm.state_dict()
    torch.save({"iteration": 2, "actor": sd, "best": (0.0, sd, 0)}, tmp_path / "state.pt")
    out = tmp_path / "judged.json"
    assert refit.main(["judge", "--model", MODEL, "--run", str(tmp_path / "state.pt"),
                       "--judge", "fresh,val", "--judge-episodes", "3",
                       "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["results"]
    assert [r["actor"] for r in rows] == ["iteration 2 (last)", "iteration 0 (kept)"]
    assert all(r[f"{j}_paired"] == 0.0 for r in rows for j in ("fresh", "val"))


def test_a_report_records_its_own_command_and_too_few_episodes_are_refused(labels, tmp_path,
                                                                            capsys):
    out = tmp_path / "cmd.json"
    args = ["fit", "--model", MODEL, "--labels", str(labels), "--out", str(out),
            "--target", "proximal", "--steps", "0", "--judge-episodes", "2"]
    assert refit.main(args) == 0
    assert json.loads(out.read_text())["command"] == "python -m training.refit " + " ".join(args)
    with pytest.raises(SystemExit) as e:
        refit.main(args[:-1] + ["0"])
    assert e.value.code == 2 and "at least 1, not 0" in capsys.readouterr().err
