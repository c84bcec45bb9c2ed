"""Scenario generation, validation (field at fault) and the JSON file round trip."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest
from conftest import SCENARIOS

from wncs import scenario as scn
from wncs.scenario import ScenarioError

SHIPPED = [(4, 5, 6), (5, 5, 5), (8, 10, 12), (10, 10, 10), (12, 15, 18), (15, 15, 15),
           (20, 20, 20)]  # (L, N, M), K = N


def ctrb_rank(A, B):
    K = A.shape[0]
    blocks, X = [], B
    for _ in range(K):
        blocks.append(X)
        X = A @ X
    return np.linalg.matrix_rank(np.hstack(blocks))


def pbh_controllable(A, B):
    """Popov-Belevitch-Hautus test: rank [λI − A, B] = K for every eigenvalue λ."""
    K = A.shape[0]
    return all(
        np.linalg.matrix_rank(np.hstack([lam * np.eye(K) - A, B])) == K
        for lam in np.linalg.eigvals(A)
    )


def check_structure(sc):
    K, M, N, L = sc.K, sc.M, sc.N, sc.L
    assert sc.A.shape == (K, K) and sc.B.shape == (K, N) and sc.C.shape == (M, K)
    lam = np.linalg.eigvals(sc.A)
    assert np.all(np.abs(lam.imag) < 1e-8)
    assert np.all((lam.real > 1.0) & (lam.real < 1.1)), lam
    # dense coupling, not a diagonal plant
    off = sc.A[~np.eye(K, dtype=bool)]
    assert np.all(np.abs(off) > 1e-8)
    assert ctrb_rank(sc.A, sc.B) == K and pbh_controllable(sc.A, sc.B)
    assert ctrb_rank(sc.A.T, sc.C.T) == K and pbh_controllable(sc.A.T, sc.C.T)
    T = sc.transitions
    assert T.shape == (M + N, L, sc.H, sc.H)
    assert np.all(T >= 0)
    np.testing.assert_allclose(T.sum(axis=-1), 1.0, atol=1e-12)
    # ergodic (irreducible and aperiodic): a power of every chain is strictly positive
    Tp = np.linalg.matrix_power(T.reshape(-1, sc.H, sc.H), sc.H)
    assert np.all(Tp > 0)
    # time-correlated: staying is likelier than any single move
    diag = np.diagonal(T, axis1=-2, axis2=-1)
    assert np.all(diag >= 0.5 - 1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("dims", [(3, 3, 2, 3), (5, 5, 5, 5), (4, 6, 4, 4)])
def test_generated_scenario_structure(seed, dims):
    K, M, N, L = dims
    sc = scn.generate(K, M, N, L, seed=seed, bad_bias=1.5, stay_lo=0.5, stay_hi=0.9)
    check_structure(sc)
    diag = np.diagonal(sc.transitions, axis1=-2, axis2=-1)[..., 1:-1]
    assert np.all((diag >= 0.5) & (diag <= 0.9))
    for m in (sc.W, sc.Q):
        np.testing.assert_array_equal(m, np.eye(K))
    np.testing.assert_array_equal(sc.V, np.eye(M))
    np.testing.assert_array_equal(sc.R, np.eye(N))
    np.testing.assert_array_equal(sc.gains, [10.0**e for e in range(-10, 0)])
    assert sc.recipe["eig_range"] == [1.0, 1.1]


def test_generation_reproducible():
    a = scn.generate(4, 3, 3, 3, seed=5)
    b = scn.generate(4, 3, 3, 3, seed=5)
    c = scn.generate(4, 3, 3, 3, seed=6)
    assert a.to_dict() == b.to_dict()
    assert a.content_hash() == b.content_hash()
    assert not np.array_equal(a.A, c.A)


def test_bad_bias_moves_down_more_often():
    sc = scn.generate(3, 3, 2, 3, seed=0, bad_bias=2.0)
    T = sc.transitions
    h = np.arange(1, sc.H - 1)  # interior rows
    down = T[..., h, h - 1]
    up = T[..., h, h + 1]
    assert down.shape == (5, 3, sc.H - 2)
    np.testing.assert_allclose(down, 2.0 * up, rtol=1e-12)


def test_save_load_round_trip_exact(tmp_path):
    sc = scn.generate(4, 3, 3, 2, seed=9, bad_bias=1.5)
    path = tmp_path / "s.json"
    scn.save(sc, path)
    back = scn.load(path)
    assert back.to_dict() == sc.to_dict()
    for name in ("A", "B", "C", "W", "V", "Q", "R", "gains", "transitions"):
        a, b = getattr(sc, name), getattr(back, name)
        assert a.dtype == b.dtype == np.float64
        np.testing.assert_array_equal(a, b)  # bit-exact
    for name in ("name", "seed", "K", "M", "N", "L", "p_max_dbm", "noise_dbm", "rate",
                 "blocklength", "x_max", "beta", "slot_ms", "version"):
        assert getattr(sc, name) == getattr(back, name)
    assert back.content_hash() == sc.content_hash()
    # second round trip writes the same bytes
    path2 = tmp_path / "s2.json"
    scn.save(back, path2)
    assert path.read_text() == path2.read_text()


def test_file_is_spec_schema(tmp_path):
    sc = scn.generate(3, 3, 2, 3, seed=1)
    path = tmp_path / "s.json"
    scn.save(sc, path)
    d = json.loads(path.read_text())
    expected = {"version", "name", "seed", "recipe", "K", "M", "N", "L", "A", "B", "C", "W",
                "V", "Q", "R", "gains", "transitions", "p_max_dbm", "noise_dbm", "rate",
                "blocklength", "x_max", "beta", "slot_ms"}
    assert set(d) == expected
    assert np.asarray(d["transitions"]).shape == (5, 3, 10, 10)
    assert np.asarray(d["C"]).shape == (3, 3)


# --------------------------------------------------------------------------- validation


@pytest.fixture()
def good():
    return scn.generate(3, 3, 2, 3, seed=4, bad_bias=1.5).to_dict()


def refused(d, field):
    with pytest.raises(ScenarioError) as ei:
        scn.from_dict(d)
    assert ei.value.field == field, str(ei.value)
    assert field in str(ei.value)
    return ei.value


def test_good_dict_accepted(good):
    sc = scn.from_dict(good)
    check_structure(sc)


def test_scenario_error_is_value_error():
    assert issubclass(ScenarioError, ValueError)


@pytest.mark.parametrize("field", ["A", "B", "C", "W", "V", "Q", "R"])
def test_wrong_shape_drops_a_row(good, field):
    good[field] = good[field][:-1]
    refused(good, field)


@pytest.mark.parametrize("field", ["A", "B", "C", "V", "R"])
def test_wrong_shape_drops_a_column(good, field):
    good[field] = [row[:-1] for row in good[field]]
    refused(good, field)


def test_wrong_shape_ragged(good):
    good["A"][1] = good["A"][1] + [0.0]
    refused(good, "A")


def test_wrong_shape_transitions(good):
    good["transitions"] = good["transitions"][:-1]  # one device short
    refused(good, "transitions")
    t = copy.deepcopy(scn.generate(3, 3, 2, 3, seed=4).to_dict())
    t["transitions"] = [[ch[:, :-1].tolist() for ch in map(np.asarray, dev)]
                        for dev in t["transitions"]]
    refused(t, "transitions")


def test_sizes_inconsistent_with_matrices(good):
    good["K"] = 4
    refused(good, "A")


def test_non_stochastic_transition_row(good):
    row = good["transitions"][2][1][4]
    row[4] += 0.05
    e = refused(good, "transitions")
    assert "[2][1][4]" in str(e)


def test_negative_transition_probability(good):
    # the row still sums to one but has a negative entry
    row = [0.0] * 10
    row[5], row[6] = -0.5, 1.5
    good["transitions"][0][0][5] = row
    refused(good, "transitions")


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("field", ["A", "B", "C", "W", "V", "Q", "R"])
def test_non_finite_matrix_entry(good, field, bad):
    good[field][0][0] = bad
    refused(good, field)


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_transition(good, bad):
    good["transitions"][1][2][3][3] = bad
    refused(good, "transitions")


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_gain(good, bad):
    good["gains"][3] = bad
    refused(good, "gains")


@pytest.mark.parametrize("field", ["p_max_dbm", "noise_dbm", "rate", "x_max", "beta", "slot_ms"])
def test_non_finite_scalar(good, field):
    good[field] = math.nan
    refused(good, field)
    good[field] = math.inf
    refused(good, field)


def test_non_finite_in_file_named(tmp_path, good):
    good["A"][1][2] = math.nan
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(good))  # writes the NaN literal
    with pytest.raises(ScenarioError) as ei:
        scn.load(path)
    assert ei.value.field == "A"


@pytest.mark.parametrize("factor", [1.2, 0.9, -1.0])
def test_eigenvalues_outside_recipe_range(good, factor):
    good["A"] = (factor * np.asarray(good["A"])).tolist()
    refused(good, "A")


def test_complex_eigenvalues_refused(good):
    # a rotation scaled to modulus 1.05: |λ| inside (1.0, 1.1), λ itself not real
    th = 0.3
    Rm = 1.05 * np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
    Rm[2, 2] = 1.05
    good["A"] = Rm.tolist()
    refused(good, "A")


def test_eigenvalues_checked_against_declared_range(good):
    lam = np.abs(np.linalg.eigvals(np.asarray(good["A"])))
    good["recipe"]["eig_range"] = [lam.min() + 1e-6, 1.1]  # excludes the smallest
    refused(good, "A")
    good["recipe"]["eig_range"] = [0.5, 1.5]
    scn.from_dict(good)


def test_gains_not_ascending(good):
    good["gains"][2], good["gains"][3] = good["gains"][3], good["gains"][2]
    refused(good, "gains")


def test_gains_nonpositive(good):
    good["gains"][0] = 0.0
    refused(good, "gains")


@pytest.mark.parametrize("field", ["A", "transitions", "L", "gains", "beta"])
def test_missing_field(good, field):
    del good[field]
    refused(good, field)


def test_unknown_field(good):
    good["colour"] = "blue"
    refused(good, "colour")


def test_channels_exceed_devices(good):
    good["L"] = 6  # M + N = 5
    refused(good, "L")


def test_non_symmetric_covariance(good):
    good["W"][0][1] = 0.3
    refused(good, "W")


def test_not_json(tmp_path):
    path = tmp_path / "x.json"
    path.write_text("{not json")
    with pytest.raises(ScenarioError):
        scn.load(path)


# --------------------------------------------------------------------------- shipped files


def test_shipped_file_set():
    names = sorted(p.name for p in SCENARIOS.glob("*.json"))
    assert names == sorted(f"L{L}-N{N}-M{M}.json" for L, N, M in SHIPPED)
    assert (SCENARIOS / "L5-N5-M5.json").exists()


@pytest.mark.parametrize("L,N,M", SHIPPED)
def test_shipped_scenario_loads_and_validates(L, N, M):
    sc = scn.load(SCENARIOS / f"L{L}-N{N}-M{M}.json")
    assert (sc.L, sc.N, sc.M, sc.K) == (L, N, M, N)
    assert sc.name == f"L{L}-N{N}-M{M}"
    check_structure(sc)
    for m, n in ((sc.W, sc.K), (sc.Q, sc.K), (sc.V, sc.M), (sc.R, sc.N)):
        np.testing.assert_array_equal(m, np.eye(n))
    np.testing.assert_array_equal(sc.gains, [10.0**e for e in range(-10, 0)])
    assert (sc.p_max_dbm, sc.noise_dbm, sc.rate, sc.blocklength) == (23.0, -60.0, 2.0, 200)
    assert (sc.x_max, sc.beta) == (100.0, 0.99)
    assert sc.recipe["eig_range"] == [1.0, 1.1]
    # round trip through the dict is exact
    assert scn.from_dict(sc.to_dict()).to_dict() == sc.to_dict()


def test_shipped_calibration_chosen_once():
    recipes = [scn.load(SCENARIOS / f"L{L}-N{N}-M{M}.json").recipe for L, N, M in SHIPPED]
    keys = ("bad_bias", "stay_lo", "stay_hi")
    assert all(k in r for r in recipes for k in keys)
    assert len({tuple(r[k] for k in keys) for r in recipes}) == 1


# --------------------------------------------------------------------------- command line


def _bad_shape(d):
    d["B"] = d["B"][:-1]
    return "B"


def _bad_row(d):
    d["transitions"][0][1][2][2] += 0.25
    return "transitions"


def _bad_nan(d):
    d["C"][0][1] = math.nan
    return "C"


def _bad_eig(d):
    d["A"] = (1.3 * np.asarray(d["A"])).tolist()
    return "A"


@pytest.mark.parametrize("spoil", [_bad_shape, _bad_row, _bad_nan, _bad_eig])
def test_cli_refuses_bad_scenario_one_line(tmp_path, spoil):
    import subprocess
    import sys

    from conftest import ROOT

    d = scn.load(SCENARIOS / "L4-N5-M6.json").to_dict()
    field = spoil(d)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    proc = subprocess.run(
        [sys.executable, "-m", "sim", "evaluate", "--scenario", str(path), "--policy",
         "round_robin+lqr", "--episodes", "1"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert f"field '{field}'" in lines[0], lines[0]


def test_derived_tables_belong_to_one_scenario_object():
    """The content hash is computed once per object; a scenario made from another with
    dataclasses.replace gets its own derived tables, hash included."""
    import dataclasses

    sc = scn.load(SCENARIOS / "L5-N5-M5.json")
    h = sc.content_hash()
    assert sc.content_hash() is h  # the cached string
    other = dataclasses.replace(sc, A=sc.A * 1.0001)
    assert other.content_hash() != h
    assert dataclasses.replace(sc).content_hash() == h
