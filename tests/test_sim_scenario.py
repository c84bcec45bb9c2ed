"""``python -m sim scenario``: a calibrated scenario file and its loss rates for a user's plant."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT, SCENARIOS

from service.runtime import read_loss_rates
from sim import calibrate
from sim.__main__ import main
from wncs import scenario as scn
from wncs.policies import LOSS_AWARE_SCHEDULERS, make_policy


def run(capsys, *argv):
    rc = main(["scenario", *map(str, argv)])
    out = capsys.readouterr()
    return rc, out.out, out.err


def plant(K=4, M=3, N=2, seed=0):
    rng = np.random.default_rng(seed)
    return {"A": np.eye(K) + 0.05 * rng.standard_normal((K, K)),
            "B": rng.standard_normal((K, N)), "C": rng.standard_normal((M, K)),
            "W": 0.1 * np.eye(K), "V": 0.01 * np.eye(M)}


def test_random_plant_with_loss_rates_ready_for_the_service(tmp_path, capsys):
    out, rates = tmp_path / "mine.json", tmp_path / "loss_rates.json"
    rates.write_text(json.dumps({"other": {"scenario_hash": "x", "rates": {}}}))
    rc, text, err = run(capsys, "--L", 3, "--N", 2, "--M", 3, "--seed", 4, "--out", out,
                        "--loss-rates", rates)
    assert rc == 0, err
    sc = scn.load(out)
    assert (sc.K, sc.M, sc.N, sc.L, sc.seed) == (2, 3, 2, 3, 4)
    assert sc.name == "L3-N2-M3-seed4"
    # the calibrated chains of SPEC §2, as the shipped files have them
    for key, value in (("bad_bias", calibrate.BAD_BIAS), ("stay_lo", calibrate.STAY_LO),
                       ("stay_hi", calibrate.STAY_HI)):
        assert sc.recipe[key] == value
    assert f"wrote {out}" in text and sc.content_hash()[:12] in text
    table = json.loads(rates.read_text())
    assert set(table) == {"other", sc.name}  # the other entries are kept
    entry = table[sc.name]
    assert entry["scenario_hash"] == sc.content_hash()
    assert (entry["seed"], entry["episodes"]) == (calibrate.CALIBRATION_SEED,
                                                  calibrate.CALIBRATION_EPISODES)
    # the service's own reader finds them, and the loss-aware policies build from them
    got = read_loss_rates(rates, sc)
    assert set(got) == set(LOSS_AWARE_SCHEDULERS)
    for E in got.values():
        assert len(E) == sc.N and all(0.0 <= e <= 1.0 for e in E)
    for name in ("sa_aoi+sa_lqr", "voi+sa_lqr", "round_robin+modified_lqr"):
        make_policy(name, sc, got)
    np.testing.assert_array_equal(
        got["sa_aoi"], calibrate.estimate_loss_rates(sc, "sa_aoi"))


def test_state_dimension_option_and_channel_options(tmp_path, capsys):
    out = tmp_path / "s.json"
    rc, _, err = run(capsys, "--L", 2, "--N", 3, "--M", 2, "--K", 7, "--seed", 1, "--out", out,
                     "--no-loss-rates", "--bad-bias", 2.0, "--stay-lo", 0.6, "--stay-hi", 0.8,
                     "--slot-ms", 5, "--p-max-dbm", 20, "--noise-dbm", -70, "--rate", 1.5,
                     "--blocklength", 100, "--name", "wide")
    assert rc == 0, err
    sc = scn.load(out)
    assert (sc.K, sc.M, sc.N, sc.L, sc.name) == (7, 2, 3, 2, "wide")
    assert (sc.slot_ms, sc.p_max_dbm, sc.noise_dbm, sc.rate, sc.blocklength) == (
        5.0, 20.0, -70.0, 1.5, 100)
    assert (sc.recipe["bad_bias"], sc.recipe["stay_lo"], sc.recipe["stay_hi"]) == (2.0, 0.6, 0.8)
    T = sc.transitions
    h = np.arange(1, sc.H - 1)
    np.testing.assert_allclose(T[..., h, h - 1], 2.0 * T[..., h, h + 1], rtol=1e-12)
    stay = np.diagonal(T, axis1=-2, axis2=-1)[..., 1:-1]
    assert np.all((stay >= 0.6) & (stay <= 0.8))
    assert not (tmp_path / "loss_rates.json").exists()


def test_large_state_dimension(tmp_path, capsys):
    out = tmp_path / "big.json"
    rc, _, err = run(capsys, "--L", 2, "--N", 2, "--M", 2, "--K", 60, "--out", out,
                     "--no-loss-rates")
    assert rc == 0, err
    sc = scn.load(out)
    assert sc.K == 60 and sc.recipe["method"] == "orthogonal"
    assert sc.recipe["draws"] <= scn.MAX_DRAWS


def test_same_seed_same_file(tmp_path, capsys):
    files = []
    for i, seed in enumerate((2, 2, 3)):
        out = tmp_path / f"s{i}.json"
        assert run(capsys, "--L", 3, "--N", 3, "--M", 3, "--seed", seed, "--name", "same",
                   "--out", out, "--no-loss-rates")[0] == 0
        files.append(out.read_bytes())
    assert files[0] == files[1] and files[0] != files[2]


def test_reproduces_a_shipped_file(tmp_path, capsys):
    """With the shipped scenario's seed and name the command draws the shipped file (A to the
    last bits of the BLAS kernel's product, see test_scenario)."""
    shipped = scn.load(SCENARIOS / "L4-N5-M6.json")
    out = tmp_path / "L4-N5-M6.json"
    rc, _, err = run(capsys, "--L", 4, "--N", 5, "--M", 6, "--seed", shipped.seed,
                     "--name", "L4-N5-M6", "--out", out, "--no-loss-rates")
    assert rc == 0, err
    a, b = scn.load(out).to_dict(), shipped.to_dict()
    np.testing.assert_allclose(a.pop("A"), b.pop("A"), rtol=0, atol=1e-13)
    assert a == b


@pytest.mark.parametrize("fmt", ["npz", "json"])
def test_own_plant(tmp_path, capsys, fmt):
    p = plant()
    p["R"] = np.diag([1.0, 2.0])
    path = tmp_path / f"cart.{fmt}"
    if fmt == "npz":
        np.savez(path, **p)
    else:
        path.write_text(json.dumps({k: v.tolist() for k, v in p.items()}))
    out, rates = tmp_path / "cart-scn.json", tmp_path / "lr.json"
    extra = ["--loss-rates", rates] if fmt == "npz" else ["--no-loss-rates"]
    rc, text, err = run(capsys, "--plant", path, "--L", 3, "--seed", 9, "--out", out, *extra)
    assert rc == 0, err
    sc = scn.load(out)
    assert (sc.K, sc.M, sc.N, sc.L, sc.name, sc.seed) == (4, 3, 2, 3, "cart", 9)
    for key in ("A", "B", "C", "W", "V", "R"):
        np.testing.assert_array_equal(getattr(sc, key), p[key])
    np.testing.assert_array_equal(sc.Q, np.eye(4))
    if fmt == "npz":
        assert read_loss_rates(rates, sc) is not None
        assert "entry 'cart'" in text
    else:
        assert not rates.exists()


def _refused(capsys, *argv):
    rc, _, err = run(capsys, *argv)
    assert rc == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


def _plant_file(tmp_path, **change):
    p = plant()
    for k, v in change.items():
        if v is None:
            del p[k]
        else:
            p[k] = v
    path = tmp_path / "p.npz"
    np.savez(path, **p)
    return path


@pytest.mark.parametrize("change,field,words", [
    ({"B": np.ones((3, 2))}, "B", "expected (4, ?)"),
    ({"C": np.ones((3, 5))}, "C", "expected (?, 4)"),
    ({"W": np.full((4, 4), np.nan)}, "W", "non-finite"),
    ({"V": -np.eye(3)}, "V", "positive definite"),
    ({"V": None}, "V", "is missing"),
    ({"S": np.eye(2)}, "S", "is not a plant matrix"),
    ({"A": np.diag([1.01, 1.02, 1.03, 1.04]), "B": np.vstack([np.ones((3, 2)), np.zeros((1, 2))])},
     "B", "not controllable"),
    ({"A": np.diag([1.01, 1.02, 1.03, 1.04]), "C": np.hstack([np.ones((3, 3)), np.zeros((3, 1))])},
     "C", "not observable"),
])
def test_own_plant_refused_with_field_and_fix(tmp_path, capsys, change, field, words):
    path = _plant_file(tmp_path, **change)
    line = _refused(capsys, "--plant", path, "--L", 3, "--no-loss-rates",
                    "--out", tmp_path / "o.json")
    assert f"'{field}'" in line and words in line, line
    assert not (tmp_path / "o.json").exists()


def test_uncontrollable_names_the_mode_and_the_fix(tmp_path, capsys):
    A = np.diag([1.01, 1.02, 1.03, 1.04])
    B = np.vstack([np.ones((3, 2)), np.zeros((1, 2))])
    line = _refused(capsys, "--plant", _plant_file(tmp_path, A=A, B=B), "--L", 2,
                    "--no-loss-rates")
    assert "1.04" in line and "column" in line


@pytest.mark.parametrize("argv,words", [
    (["--L", 3, "--N", 2], "--M"),
    (["--L", 9, "--N", 2, "--M", 3], "exceed"),
    (["--L", 2, "--N", 2, "--M", 2, "--stay-lo", 0.9, "--stay-hi", 0.5], "--stay-lo"),
    (["--L", 2, "--N", 2, "--M", 2, "--stay-hi", 1.0], "ergodic"),
    (["--L", 2, "--N", 2, "--M", 2, "--bad-bias", 0], "--bad-bias"),
    (["--L", 2, "--N", 2, "--M", 2, "--name", "../up"], "'name'"),
])
def test_bad_command_lines(tmp_path, capsys, argv, words):
    assert words in _refused(capsys, *argv, "--out", tmp_path / "o.json", "--no-loss-rates")


def test_plant_sizes_must_agree(tmp_path, capsys):
    line = _refused(capsys, "--plant", _plant_file(tmp_path), "--L", 2, "--N", 5,
                    "--no-loss-rates", "--out", tmp_path / "o.json")
    assert "--N 5" in line


def test_missing_or_unreadable_plant_file(tmp_path, capsys):
    assert "no such file" in _refused(capsys, "--plant", tmp_path / "none.npz", "--L", 2)
    bad = tmp_path / "p.json"
    bad.write_text("{not json")
    assert "not valid JSON" in _refused(capsys, "--plant", bad, "--L", 2)
    txt = tmp_path / "p.txt"
    txt.write_text("1 2 3")
    assert ".npz or a .json" in _refused(capsys, "--plant", txt, "--L", 2)


def test_shipped_names_are_protected(tmp_path, capsys):
    """A scenario named like a shipped one but not equal to it would replace the shipped
    scenario's loss rates: refused."""
    rates = tmp_path / "lr.json"
    line = _refused(capsys, "--L", 5, "--N", 5, "--M", 5, "--seed", 1, "--name", "L5-N5-M5",
                    "--out", tmp_path / "o.json", "--loss-rates", rates)
    assert "shipped" in line
    assert not rates.exists()


def test_cli_one_line_error(tmp_path):
    path = _plant_file(tmp_path, B=np.ones((3, 2)))
    proc = subprocess.run([sys.executable, "-m", "sim", "scenario", "--plant", str(path),
                           "--L", "2", "--no-loss-rates", "--out", str(tmp_path / "o.json")],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "field 'B'" in lines[0], proc.stderr
