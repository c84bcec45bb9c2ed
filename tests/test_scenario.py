"""Scenario generation, validation (field at fault) and the JSON file round trip."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest
from conftest import SCENARIOS
from hypothesis import given
from hypothesis import strategies as st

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


# --------------------------------------------------------------------------- large K


def modal_controllable(A, B):
    """Modal test for A with distinct eigenvalues: every left eigenvector (row of X⁻¹,
    A = X Λ X⁻¹) has a non-zero product with B."""
    lam, X = np.linalg.eig(A)
    gaps = np.abs(lam[:, None] - lam[None, :])[~np.eye(len(lam), dtype=bool)]
    assert gaps.min() > 1e-9  # distinct, so the test applies
    Wl = np.linalg.inv(X)
    reach = np.linalg.norm(Wl @ B, axis=1) / np.linalg.norm(Wl, axis=1)
    return bool(reach.min() > 1e-10 * max(1.0, np.linalg.norm(B, 2)))


def _eigvec_cond(A):
    """Condition number of A's eigenvector matrix with unit columns: at most √K times the
    smallest over column scalings (van der Sluis), hence ≤ √K · cond(T) for A = T Λ T⁻¹."""
    _, X = np.linalg.eig(A)
    return np.linalg.cond(X / np.linalg.norm(X, axis=0))


@pytest.mark.parametrize("dims", [(30, 30, 30, 3), (50, 50, 50, 3), (100, 100, 100, 2),
                                  (50, 5, 5, 3), (100, 3, 2, 3)])
def test_large_k_within_documented_draws(monkeypatch, dims):
    """K beyond the rejection draw's reach: at most MAX_DRAWS (A, B, C) draws, counted by
    the controllability tests the draw runs (one or two per draw), never by time."""
    K, M, N, L = dims
    calls = []
    real = scn.controllable

    def counting(A, B, tol=scn.RANK_TOL):
        calls.append(A.shape)
        return real(A, B, tol)

    monkeypatch.setattr(scn, "controllable", counting)
    sc = scn.generate(K, M, N, L, seed=K + M, bad_bias=1.5, stay_lo=0.5, stay_hi=0.9)
    draws = sc.recipe["draws"]
    assert sc.recipe["method"] == "orthogonal"
    assert 1 <= draws <= scn.MAX_DRAWS
    assert draws <= len(calls) <= 2 * draws
    assert (sc.K, sc.M, sc.N, sc.L) == (K, M, N, L)
    lam = np.linalg.eigvals(sc.A)
    assert np.all(np.abs(lam.imag) < 1e-8)
    assert np.all((lam.real > 1.0) & (lam.real < 1.1)), (lam.real.min(), lam.real.max())
    assert _eigvec_cond(sc.A) <= np.sqrt(K) * sc.recipe["max_cond"]
    off = sc.A[~np.eye(K, dtype=bool)]
    assert np.all(np.abs(off) > 1e-12)  # dense coupling
    # independent references: the modal test, and B (C) alone where it spans the state
    assert modal_controllable(sc.A, sc.B) and modal_controllable(sc.A.T, sc.C.T)
    if N >= K:
        assert np.linalg.matrix_rank(sc.B) == K
    if M >= K:
        assert np.linalg.matrix_rank(sc.C) == K
    # the file validates, declared eigenvalue range included
    assert scn.from_dict(sc.to_dict()).content_hash() == sc.content_hash()


def test_large_k_same_seed_same_file(tmp_path):
    paths = []
    for i, seed in enumerate((3, 3, 4)):
        p = tmp_path / f"s{i}.json"
        scn.save(scn.generate(40, 6, 5, 4, seed=seed, bad_bias=1.5), p)
        paths.append(p)
    assert paths[0].read_bytes() == paths[1].read_bytes()
    assert paths[0].read_bytes() != paths[2].read_bytes()


def test_method_chosen_by_k_and_recorded():
    small = scn.generate(8, 4, 4, 3, seed=2)
    assert "method" not in small.recipe and "draws" not in small.recipe  # the shipped recipe
    assert small.to_dict() == scn.generate(8, 4, 4, 3, seed=2, method="rejection").to_dict()
    big = scn.generate(scn.REJECTION_MAX_K + 1, 4, 4, 3, seed=2)
    assert big.recipe["method"] == "orthogonal"
    forced = scn.generate(8, 4, 4, 3, seed=2, method="orthogonal")
    assert forced.recipe["method"] == "orthogonal" and not np.array_equal(forced.A, small.A)
    check_structure(forced)
    with pytest.raises(ValueError, match="method"):
        scn.generate(3, 3, 2, 3, seed=0, method="qr")


def test_rejection_draw_gives_up(monkeypatch):
    monkeypatch.setattr(scn, "REJECTION_MAX_T_DRAWS", 50)
    with pytest.raises(ValueError, match="orthogonal"):
        scn.generate(30, 3, 3, 3, seed=0, method="rejection")


@pytest.mark.parametrize("L,N,M", [
    pytest.param(*s, marks=pytest.mark.slow) if s == (20, 20, 20) else s for s in SHIPPED])
def test_generate_reproduces_shipped_files(L, N, M):
    """The shipped files' recipe (sim/calibrate.py make_scenarios): every field as shipped;
    A up to the last bits its product T diag(λ) T⁻¹ takes from the BLAS kernel."""
    shipped = scn.load(SCENARIOS / f"L{L}-N{N}-M{M}.json")
    sc = scn.generate(N, M, N, L, seed=shipped.seed, bad_bias=1.5, stay_lo=0.5, stay_hi=0.9)
    a, b = sc.to_dict(), shipped.to_dict()
    np.testing.assert_allclose(a.pop("A"), b.pop("A"), rtol=0, atol=1e-13)
    assert a == b


# --------------------------------------------------------------------------- controllability


def test_staircase_known_answers():
    dt = 0.01
    A = np.array([[1.0, dt], [0.0, 1.0]])  # double integrator: a 2×2 Jordan block at 1
    assert scn.controllable(A, np.array([[dt * dt / 2], [dt]]))
    assert scn.controllable(A.T, np.array([[1.0], [0.0]]))  # position observed
    part = scn.uncontrollable_part(A, np.array([[1.0], [0.0]]))  # pushes position only
    np.testing.assert_allclose(part, [[1.0]])
    # the same, seen through a random similarity: Kalman and PBH by eigenvalues blur here
    rng = np.random.default_rng(0)
    T = rng.standard_normal((2, 2))
    part = scn.uncontrollable_part(T @ A @ np.linalg.inv(T), T @ np.array([[1.0], [0.0]]))
    assert part.shape == (1, 1) and abs(part[0, 0] - 1.0) < 1e-8
    # repeated eigenvalue: two inputs cannot reach a 3-dimensional eigenspace
    part = scn.uncontrollable_part(1.05 * np.eye(3), np.eye(3)[:, :2])
    np.testing.assert_allclose(part, [[1.05]])
    assert scn.controllable(1.05 * np.eye(3), np.eye(3))


@given(st.integers(1, 4), st.integers(1, 3), st.integers(1, 2), st.integers(0, 2**31 - 1))
def test_staircase_finds_the_hidden_modes(k1, k2, n, seed):
    """A = Qᵀ [[A11, A12], [0, A22]] Q, B = Qᵀ [B1; 0]: the modes B cannot reach are those
    of A22, whatever orthogonal Q hides the structure."""
    rng = np.random.default_rng(seed)
    A11 = rng.standard_normal((k1, k1))
    A22 = np.diag(rng.uniform(-1.5, 1.5, size=k2))
    A12 = rng.standard_normal((k1, k2))
    B1 = rng.standard_normal((k1, n))
    if not pbh_controllable(A11, B1):
        return
    Qm, _ = np.linalg.qr(rng.standard_normal((k1 + k2, k1 + k2)))
    A = Qm.T @ np.block([[A11, A12], [np.zeros((k2, k1)), A22]]) @ Qm
    B = Qm.T @ np.vstack([B1, np.zeros((k2, n))])
    part = scn.uncontrollable_part(A, B)
    assert part.shape == (k2, k2)
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(part).real), np.sort(np.diag(A22)),
                               atol=1e-8)
    assert not scn.controllable(A, B)
    assert scn.controllable(A, np.hstack([B, Qm.T @ rng.standard_normal((k1 + k2, k2))]))


# --------------------------------------------------------------------------- a user's plant


def _plant(K=4, M=3, N=2, seed=0):
    rng = np.random.default_rng(seed)
    A = np.eye(K) + 0.05 * rng.standard_normal((K, K))
    return {"A": A, "B": rng.standard_normal((K, N)), "C": rng.standard_normal((M, K)),
            "W": 0.1 * np.eye(K), "V": 0.01 * np.eye(M)}


def test_from_plant_builds_a_valid_scenario():
    p = _plant()
    sc = scn.from_plant(**p, L=3, seed=5, name="mine", bad_bias=1.5)
    assert (sc.K, sc.M, sc.N, sc.L, sc.name, sc.seed) == (4, 3, 2, 3, "mine", 5)
    for key in ("A", "B", "C", "W", "V"):
        np.testing.assert_array_equal(getattr(sc, key), p[key])
    np.testing.assert_array_equal(sc.Q, np.eye(4))
    np.testing.assert_array_equal(sc.R, np.eye(2))
    assert "eig_range" not in sc.recipe  # a user's A may have any eigenvalues
    assert sc.recipe["bad_bias"] == 1.5
    back = scn.from_dict(sc.to_dict())
    assert back.content_hash() == sc.content_hash()
    T = sc.transitions
    assert T.shape == (5, 3, 10, 10)
    np.testing.assert_allclose(T.sum(axis=-1), 1.0, atol=1e-12)
    # the channels are drawn as generate draws them after the plant: same chains, same seed
    again = scn.from_plant(**p, L=3, seed=5, name="mine", bad_bias=1.5)
    np.testing.assert_array_equal(again.transitions, T)
    Q, R = 2.0 * np.eye(4), np.diag([1.0, 3.0])
    sc2 = scn.from_plant(**p, Q=Q, R=R, L=3, seed=5)
    np.testing.assert_array_equal(sc2.Q, Q)
    np.testing.assert_array_equal(sc2.R, R)


def _spoil_plant(key, value):
    p = _plant()
    p[key] = value(p) if callable(value) else value
    with pytest.raises(ScenarioError) as ei:
        scn.from_plant(**p, L=3, seed=0)
    assert ei.value.field == key, str(ei.value)
    return str(ei.value)


@pytest.mark.parametrize("key,value,words", [
    ("A", lambda p: p["A"][:, :3], "square"),
    ("A", lambda p: p["A"][0], "2-D"),
    ("B", lambda p: p["B"][:3], "(4, ?)"),
    ("C", lambda p: p["C"][:, :2], "(?, 4)"),
    ("W", np.eye(3), "(4, 4)"),
    ("V", np.eye(4), "(3, 3)"),
    ("W", lambda p: p["W"] - np.eye(4), "positive semi-definite"),
    ("V", lambda p: 0 * p["V"], "positive definite"),
    ("W", lambda p: p["W"] + np.triu(np.ones((4, 4)), 1), "symmetric"),
    ("B", "text", "numeric"),
])
def test_from_plant_refuses_with_the_field(key, value, words):
    assert words in _spoil_plant(key, value)


@pytest.mark.parametrize("key", ["A", "B", "C", "W", "V"])
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_from_plant_refuses_non_finite(key, bad):
    p = _plant()
    p[key] = p[key].copy()
    p[key][1, 0] = bad
    with pytest.raises(ScenarioError) as ei:
        scn.from_plant(**p, L=3, seed=0)
    assert ei.value.field == key and "[1, 0]" in str(ei.value)


def test_from_plant_refuses_uncontrollable_and_unobservable():
    A = np.diag([1.01, 1.02, 1.03])
    W, V = np.eye(3), np.eye(1)
    with pytest.raises(ScenarioError) as ei:
        scn.from_plant(A, np.array([[1.0], [1.0], [0.0]]), np.ones((1, 3)), W, V, L=2, seed=0)
    assert ei.value.field == "B" and "1.03" in str(ei.value) and "column" in str(ei.value)
    with pytest.raises(ScenarioError) as ei:
        scn.from_plant(A, np.ones((3, 1)), np.array([[1.0, 0.0, 1.0]]), W, V, L=2, seed=0)
    assert ei.value.field == "C" and "1.02" in str(ei.value) and "row" in str(ei.value)


@pytest.mark.parametrize("L", [0, 6, 2.5, True])
def test_from_plant_refuses_channel_count(L):
    with pytest.raises(ScenarioError) as ei:
        scn.from_plant(**_plant(), L=L, seed=0)
    assert ei.value.field == "L"
