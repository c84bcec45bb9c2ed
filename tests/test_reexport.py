"""The graph's masked solve (Newton–Schulz) and the re-export of shipped actors."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from sim.calibrate import load_loss_rates  # noqa: E402
from sim.paths import scenario_path  # noqa: E402
from training import builder  # noqa: E402
from training import reexport as rx  # noqa: E402
from training.policies import (  # noqa: E402
    _masked_system,
    masked_spectrum,
    newton_schulz_solve,
    solve_plan,
)
from wncs.lqr import SubsetGain, modified_lqr  # noqa: E402
from wncs.scenario import load  # noqa: E402

MODELS = scenario_path("L10-N10-M10").parents[1] / "models"
SHIPPED = ["L10-N10-M10", "L15-N15-M15", "L20-N20-M20"]


def subset_gain(name):
    sc = load(scenario_path(name))
    sol = modified_lqr(sc.A, sc.B, sc.Q, sc.R, sc.beta, load_loss_rates(sc)["sa_aoi"])
    return sc, SubsetGain(sc.A, sc.B, sc.R, sol.S, sc.beta)


def masks(N, n, binary, rng):
    if binary:  # set sizes from empty to full
        return (rng.random((n, N)) < rng.random((n, 1))).astype(np.float64)
    # sigmoid-like weights, bunched near 0, spread, and near 1
    return rng.random((n, N)) ** rng.choice([0.1, 1.0, 10.0], (n, 1))


def solve_errors(G, H, p, x, iters, c):
    """Per-state ‖z − z*‖∞ / ‖z*‖∞ of the float32 graph solve against float64 LAPACK."""
    M = p[:, :, None] * G[None] * p[:, None, :] + (1 - p)[:, :, None] * np.eye(len(G))
    b = p * (x @ H.T)
    z_ref = np.linalg.solve(M, b[..., None])[..., 0]
    f32 = torch.float32
    Mt = _masked_system(torch.tensor(G, dtype=f32), torch.tensor(p, dtype=f32))
    z = newton_schulz_solve(Mt, torch.tensor(b, dtype=f32), c, iters).double().numpy()
    scale = np.maximum(np.abs(z_ref).max(axis=1), 1e-30)
    return np.abs(z - z_ref).max(axis=1) / np.where(np.abs(b).max(axis=1) > 0, scale, 1.0), M


@pytest.mark.parametrize("binary", [True, False], ids=["turns", "subset"])
@pytest.mark.parametrize("name", SHIPPED)
def test_newton_schulz_solve_matches_float64_on_the_shipped_systems(name, binary):
    sc, g = subset_gain(name)
    rng = np.random.default_rng(7)
    p = masks(sc.N, 3000, binary, rng)
    x = rng.standard_normal((3000, sc.K)) * 10.0 ** rng.uniform(-3, 4, (3000, 1))
    c, iters = solve_plan(g.G, binary)
    err, M = solve_errors(g.G, g.H, p, x, iters, c)
    assert err.max() <= 1e-4
    # the spectral bound the iteration count rests on holds
    lo, hi = masked_spectrum(g.G, binary)
    ev = np.linalg.eigvalsh(M)
    assert lo > 0 and ev.min() >= lo * (1 - 1e-9) and ev.max() <= hi * (1 + 1e-9)
    # and the check can fail: half the steps are not enough
    assert solve_errors(g.G, g.H, p, x, iters // 2, c)[0].max() > 1e-4


def test_fractional_lower_bound_is_reached_near_its_minimiser():
    """At p = 1/(2λ₋) on λ₋'s eigenvector's support the bound 1 − 1/(4λ₋) is nearly tight."""
    G = np.diag([0.8, 3.0, 5.0])
    lo, hi = masked_spectrum(G, binary=False)
    assert lo == pytest.approx(1 - 1 / 3.2) and hi == 5.0
    p = np.array([1 / 1.6, 0.0, 0.0])
    M = np.diag(p) @ G @ np.diag(p) + np.diag(1 - p)
    assert np.linalg.eigvalsh(M).min() == pytest.approx(lo)
    assert masked_spectrum(np.diag([0.3, 2.0]), binary=False)[0] == pytest.approx(0.3)
    with pytest.raises(ValueError, match="positive definite"):
        solve_plan(np.diag([1.0, -1.0]), binary=True)


def test_shipped_turns_actor_reexports_identically_with_a_smaller_graph(tmp_path):
    src = MODELS / "gca-L10-N10-M10.onnx"
    out = tmp_path / src.name
    rep = rx.reexport(src, out, episodes=4)
    assert rep["checks"]["onnx"]["mask_differs"] == 0
    assert 0.05 < rep["checks"]["onnx"]["mask_on_fraction"] < 0.95
    assert rep["checks"]["onnx"]["a_ctrl_max_rel"] <= 1e-4
    old, new = onnx.load(str(src)), onnx.load(str(out))
    m_old = {p.key: p.value for p in old.metadata_props}
    m_new = {p.key: p.value for p in new.metadata_props}
    added = {"reexported_from_sha256", "reexport_git_commit", "solver"}
    assert {k: m_new[k] for k in m_old if k not in added} == \
        {k: v for k, v in m_old.items() if k not in added}
    assert m_new["reexported_from_sha256"] == rx.sha256(src)
    assert m_new["solver"].startswith("newton_schulz:")
    # the unrolled CG's graph had 333 non-constant nodes at this size
    n_new = rx.node_counts(out)["non_constant"]
    assert n_new <= rx.node_counts(src)["non_constant"] and n_new < 240
    assert {i.name for i in new.graph.input} == {"x_hat", "P", "u_prev", "csi", "aoi"}


def test_a_wrong_rebuild_fails_and_writes_nothing(tmp_path, monkeypatch):
    src = MODELS / "gca-L10-N10-M10.onnx"
    out = tmp_path / src.name

    build = rx.build_actor

    def off_h(*a):  # Hs off by 1 %: a buffer folded into the graph, not an initializer
        actor = build(*a)
        actor.Hs.mul_(1.01)
        return actor

    with monkeypatch.context() as m:
        m.setattr(rx, "build_actor", off_h)
        with pytest.raises(rx.ReexportError, match="does not reproduce.*a_ctrl differs"):
            rx.reexport(src, out, episodes=2)
    assert not out.exists() and not list(tmp_path.iterdir())
    model = onnx.load(str(src))
    with monkeypatch.context() as m:  # the sa_aoi loss rates ignored: LQR base gain
        m.setattr(builder, "modified_lqr", lambda *a: type("Sol", (), {"converged": False})())
        with pytest.raises(rx.ReexportError, match="buffer actor.g_scale .* differs"):
            rx.rebuild(model)
    drop = next(i for i in model.graph.initializer if i.name == "actor.ctrl_branch.3.weight")
    model.graph.initializer.remove(drop)
    with pytest.raises(rx.ReexportError, match="not in the model.*ctrl_branch.3.weight"):
        rx.rebuild(model)


@pytest.mark.parametrize("path", sorted(MODELS.glob("gca-*.onnx")), ids=lambda p: p.stem)
def test_every_shipped_actor_is_rebuilt_by_the_training_builder(path):
    """training.builder makes each shipped actor again from its stored config (including one
    that predates fields added since): every buffer the file holds is rebuilt equal, and
    the rebuilt actor gives the file's outputs on rollout and random states."""
    model = onnx.load(str(path))
    actor, sc, meta, rebuilt = rx.rebuild(model, path.name)
    assert actor.control_output == meta["control_output"]
    feeds = rx.verification_states(path, sc, episodes=1, n_random=256)
    old = rx._run(rx._session(model), feeds, ["a_com", "a_ctrl"])
    with torch.no_grad():
        t = {k: torch.from_numpy(v) for k, v in feeds.items() if k != "aoi" or actor.use_aoi}
        a_com, a_ctrl = actor(**t)
    rx.compare(old, {"a_com": a_com.numpy(), "a_ctrl": a_ctrl.numpy()}, 1e-4, path.name)
