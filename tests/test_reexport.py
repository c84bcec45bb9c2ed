"""The exported graph (training.export), its masked solve, and the re-export of shipped actors."""

from __future__ import annotations

import functools
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from sim.calibrate import load_loss_rates  # noqa: E402
from sim.paths import scenario_path  # noqa: E402
from training import builder  # noqa: E402
from training import export as ex  # noqa: E402
from training import reexport as rx  # noqa: E402
from training.policies import (  # noqa: E402
    Actor,
    _masked_system,
    jacobi_scaled,
    masked_spectrum,
    newton_schulz_solve,
    solve_plan,
)
from wncs.channel import snr, success_probability  # noqa: E402
from wncs.lqr import SubsetGain, dlqr, modified_lqr  # noqa: E402
from wncs.modelmeta import SIZES, check_model_metadata  # noqa: E402
from wncs.scenario import load  # noqa: E402

MODELS = scenario_path("L10-N10-M10").parents[1] / "models"
SHIPPED = ["L10-N10-M10", "L15-N15-M15", "L20-N20-M20"]
HID = (24, 16)
# nodes onnxruntime ran per call in the graphs the shipped ones were re-exported from
PREVIOUS_GRAPH_NODES = {"L4-N5-M6": 62, "L5-N5-M5": 55, "L8-N10-M12": 67, "L10-N10-M10": 113,
                   "L12-N15-M18": 74, "L15-N15-M15": 68, "L20-N20-M20": 123}


@functools.cache
def subset_gain(name):
    sc = load(scenario_path(name))
    sol = modified_lqr(sc.A, sc.B, sc.Q, sc.R, sc.beta, load_loss_rates(sc)["sa_aoi"])
    return sc, SubsetGain(sc.A, sc.B, sc.R, sol.S, sc.beta)


@functools.cache
def base_of(name):
    """(LQR gain F, its S, the gain correction's bound) of a scenario."""
    sc, g = subset_gain(name)
    F, S = dlqr(sc.A, sc.B, sc.Q, sc.R, sc.beta)
    return F, S, builder.gain_bound(g, F)


def masks(N, n, binary, rng):
    if binary:  # set sizes from empty to full
        return (rng.random((n, N)) < rng.random((n, 1))).astype(np.float64)
    # sigmoid-like weights, bunched near 0, spread, and near 1
    return rng.random((n, N)) ** rng.choice([0.1, 1.0, 10.0], (n, 1))


def solve_errors(G, H, p, x, iters, c, jacobi=False):
    """Per-state ‖z − z*‖∞ / ‖z*‖∞ of the float32 graph solve against float64 LAPACK; with
    ``jacobi`` the solve runs on the scaled system and z is scaled back."""
    M = p[:, :, None] * G[None] * p[:, None, :] + (1 - p)[:, :, None] * np.eye(len(G))
    b = p * (x @ H.T)
    z_ref = np.linalg.solve(M, b[..., None])[..., 0]
    Gs, Hs, d = G, H, np.ones(len(G))
    if jacobi:
        Gs, d = jacobi_scaled(G)
        Hs = H / d[:, None]
    f32 = torch.float32
    Mt = _masked_system(torch.tensor(Gs, dtype=f32), torch.tensor(p, dtype=f32))
    bt = torch.tensor(p * (x @ Hs.T), dtype=f32)
    z = newton_schulz_solve(Mt, bt, c, iters).double().numpy() / d
    scale = np.maximum(np.abs(z_ref).max(axis=1), 1e-30)
    return np.abs(z - z_ref).max(axis=1) / np.where(np.abs(b).max(axis=1) > 0, scale, 1.0), M


@pytest.mark.parametrize("binary", [True, False], ids=["turns", "subset"])
@pytest.mark.parametrize("name", SHIPPED)
def test_newton_schulz_solve_matches_float64_on_the_shipped_systems(name, binary):
    """``subset`` solves M(p) of Gs, ``turns`` (binary p) the Jacobi-scaled system."""
    sc, g = subset_gain(name)
    rng = np.random.default_rng(7)
    p = masks(sc.N, 3000, binary, rng)
    x = rng.standard_normal((3000, sc.K)) * 10.0 ** rng.uniform(-3, 4, (3000, 1))
    G = jacobi_scaled(g.G)[0] if binary else g.G
    c, iters = solve_plan(G, binary)
    err, M = solve_errors(g.G, g.H, p, x, iters, c, jacobi=binary)
    assert err.max() <= 1e-4
    # the spectral bound the iteration count rests on holds (scaled system for turns)
    lo, hi = masked_spectrum(G, binary)
    Ms = p[:, :, None] * G[None] * p[:, None, :] + (1 - p)[:, :, None] * np.eye(len(G))
    ev = np.linalg.eigvalsh(Ms)
    assert lo > 0 and ev.min() >= lo * (1 - 1e-9) and ev.max() <= hi * (1 + 1e-9)
    # and the check can fail: half the steps are not enough
    assert solve_errors(g.G, g.H, p, x, iters // 2, c, jacobi=binary)[0].max() > 1e-4


@pytest.mark.parametrize("name", SHIPPED)
def test_jacobi_scaling_needs_fewer_steps_and_keeps_the_solution(name):
    sc, g = subset_gain(name)
    Gt, d = jacobi_scaled(g.G)
    np.testing.assert_allclose(np.diag(Gt), 1.0)
    assert solve_plan(Gt, True)[1] < solve_plan(g.G, True)[1]
    # float64: the scaled system's solution, scaled back, is the unscaled one
    rng = np.random.default_rng(3)
    for p in masks(sc.N, 20, True, rng):
        S = p > 0
        h = rng.standard_normal(sc.N)
        z = np.zeros(sc.N)
        z[S] = np.linalg.solve(g.G[np.ix_(S, S)], h[S])
        zt = np.zeros(sc.N)
        zt[S] = np.linalg.solve(Gt[np.ix_(S, S)], h[S] / d[S]) / d[S]
        np.testing.assert_allclose(zt, z, rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="positive diagonal"):
        jacobi_scaled(np.diag([1.0, 0.0]))


def _graph_solve(actor, solver, p, x, binary):
    """z of ActorGraph.solve (scaled back) for float32 masks ``p`` (B, N) and states x."""
    w = ex.ActorGraph(actor, solver=solver)
    z = w.solve("p", binary)
    f = onnx.TensorProto.FLOAT
    h = onnx.helper
    graph = h.make_graph(w.g.nodes, "solve", [h.make_tensor_value_info("p", f, None),
                                              h.make_tensor_value_info("x_hat", f, None)],
                         [h.make_tensor_value_info(z, f, None)], w.g.inits)
    opsets = [h.make_opsetid("", ex.OPSET)] + ([h.make_opsetid(ex.ORT_DOMAIN, 1)]
                                               if solver == "inverse" else [])
    m = h.make_model(graph, opset_imports=opsets)
    m.ir_version = ex.IR_VERSION
    out = ex._session(m).run(None, {"p": p.astype(np.float32), "x_hat": x.astype(np.float32)})
    return out[0].astype(np.float64) * w.z_scale(binary)


@pytest.mark.parametrize("binary", [True, False], ids=["turns", "subset"])
@pytest.mark.parametrize("name", SHIPPED)
def test_inverse_solve_in_the_graph_matches_float64(name, binary):
    """The graph's one-node solve (onnxruntime's Inverse) against float64 LAPACK on the
    shipped systems, over masks from empty to full and x̂ over seven decades: within the
    1e-4 the trained Newton–Schulz steps it replaces were sized for (float32 LU on the
    scaled systems reaches 8e-5 at L15), 1e-6 in the median."""
    sc, actor = actor_for(name, control="turns" if binary else "subset",
                          prior="alt" if binary else None)
    g = subset_gain(name)[1]
    rng = np.random.default_rng(11)
    p = masks(sc.N, 2000, binary, rng)
    x = rng.standard_normal((2000, sc.K)) * 10.0 ** rng.uniform(-3, 4, (2000, 1))
    pf = p.astype(np.float32).astype(np.float64)  # the graph's float32 mask
    xf = x.astype(np.float32).astype(np.float64)
    M = pf[:, :, None] * g.G[None] * pf[:, None, :] + (1 - pf)[:, :, None] * np.eye(sc.N)
    z_ref = np.linalg.solve(M, (pf * (xf @ g.H.T))[..., None])[..., 0]
    scale = np.maximum(np.abs(z_ref).max(axis=1), 1e-30)
    err = {s: (np.abs(_graph_solve(actor, s, p, x, binary) - z_ref).max(axis=1) / scale)
           for s in ex.SOLVERS}
    ok = np.abs(z_ref).max(axis=1) > 0
    # the criterion the Newton–Schulz step counts were chosen by (solve_plan)
    assert err["inverse"][ok].max() <= 1e-4 and err["newton_schulz"][ok].max() <= 1e-4
    assert np.median(err["inverse"][ok]) <= 1e-6
    assert np.all(err["inverse"][~ok] == 0.0)  # no actuator owed: z = 0
    with pytest.raises(ValueError, match="not one of"):
        ex.ActorGraph(actor, solver="cg")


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


# ---------------------------------------------------------------------- the written graph
def actor_for(name, control="gain", com="gca", *, shared=False, layernorm=True,
              cascade=True, aoi=True, kappa=True, voi=True, prior=None, dead=()):
    """An actor of scenario ``name`` with random parameters (``dead`` branches get a zero
    output layer)."""
    sc, g = subset_gain(name)
    F, S, bound = base_of(name)
    com_shape = {"gca": (sc.D, sc.L), "prio": (sc.D,), "round": (sc.L,), None: None}[com]
    actor = Actor(sc.K, sc.M, sc.N, sc.L, com=com_shape, control_output=control,
                  cascade=cascade, layernorm=layernorm, hidden=HID, use_aoi=aoi,
                  shared=shared, x_scale=2.5, p_scale=0.7, u_scale=1.3, u_max=26.0, F=F,
                  g_scale=bound, subset=(g.G, g.H),
                  radio=builder.radio_constants(sc) if kappa else None,
                  voi=builder.voi_matrices(sc, S) if voi else None, com_prior=prior)
    gen = torch.Generator().manual_seed(5)
    with torch.no_grad():
        for n, prm in actor.named_parameters():
            if n.endswith("weight") and prm.dim() == 1:  # LayerNorm gains near 1
                prm.copy_(1 + 0.2 * torch.randn(prm.shape, generator=gen))
            else:
                prm.copy_(torch.randn(prm.shape, generator=gen) * (prm.shape[-1] ** -0.5))
        for b in dead:
            seq = getattr(actor, b)
            seq[-1].weight.zero_()
            seq[-1].bias.mul_(0.1)
    return sc, actor.eval()


CONFIGS = {
    # the shipped recipes
    "gain-voi-split": ("L5-N5-M5", dict()),
    "gain-voi-prior": ("L8-N10-M12", dict(prior="voi")),
    "gain-voi-3d": ("L12-N15-M18", dict(prior="voi")),
    "turns-alt": ("L10-N10-M10", dict(control="turns", prior="alt")),
    "turns-alt-dead": ("L15-N15-M15", dict(control="turns", prior="alt",
                                           dead=("com_branch", "ctrl_branch"))),
    # what training can export besides
    "gain-dead-ctrl": ("L5-N5-M5", dict(prior="aoi", dead=("ctrl_branch",))),
    "residual-dead": ("L5-N5-M5", dict(control="residual", prior="aoi",
                                       dead=("com_branch", "ctrl_branch"))),
    "subset": ("L10-N10-M10", dict(control="subset", voi=False)),
    "linear-no-cascade": ("L5-N5-M5", dict(control="linear", cascade=False, kappa=False,
                                           voi=False, layernorm=False)),
    "tanh-aoi-prior": ("L4-N5-M6", dict(control="tanh", prior="aoi", voi=False)),
    "td3_ctrl": ("L5-N5-M5", dict(control="linear", com=None, aoi=False, kappa=False,
                                  voi=False)),
    "td3_prio-fixed": ("L5-N5-M5", dict(control="fixed", com="prio", kappa=False,
                                        voi=False)),
    "single-round": ("L5-N5-M5", dict(control="linear", com="round", shared=True,
                                      voi=False)),
    "single-prio-gain": ("L10-N10-M10", dict(control="gain", com="prio", shared=True)),
}


@pytest.mark.parametrize("cfg", list(CONFIGS))
def test_written_graph_computes_the_actor(cfg, tmp_path):
    """The graph against the torch actor on probe states (random over many decades, gains
    at the levels and log-uniform in 10⁻¹⁴…10², gains 0, 10⁻⁴⁰ and 10³⁰, P = 0, x̂ = 0),
    every configuration the actor has; a zero output layer makes its branch a constant."""
    name, kw = CONFIGS[cfg]
    sc, actor = actor_for(name, **kw)
    model, dead = ex.actor_graph(actor)
    assert sorted(dead) == sorted(kw.get("dead", ()))
    onnx.checker.check_model(model, full_check=True)
    assert model.opset_import[0].version >= 17
    res = ex.check_against_actor(model, actor, ex.probe_states(actor, 512, seed=1))
    assert res["a_com_max_abs"] <= 1e-5 and res["a_ctrl_max_rel"] <= 1e-4
    for b in dead:  # no hidden layer of a constant branch is in the file
        assert not any(i.name.startswith(f"actor.{b}.0.") for i in model.graph.initializer)
    # written by export_actor and rebuilt from the file into the same outputs
    path = ex.export_actor(actor, tmp_path / "a.onnx", sc, {"algo": "gca", "mapping": "gca",
                                                             "knowledge": "success"})
    m = onnx.load(str(path))
    meta = {p.key: p.value for p in m.metadata_props}
    assert meta.get(ex.DEAD_KEY, "") == ",".join(dead)
    twin = Actor(sc.K, sc.M, sc.N, sc.L, com=actor.com, control_output=actor.control_output,
                 cascade=kw.get("cascade", True), layernorm=kw.get("layernorm", True),
                 hidden=HID, use_aoi=actor.use_aoi, shared=actor.shared,
                 x_scale=actor.features.x_scale, p_scale=actor.features.p_scale,
                 u_scale=actor.features.u_scale, u_max=actor.u_max, F=actor.F,
                 g_scale=actor.g_scale, subset=(actor.Gs.numpy(), actor.Hs.numpy()),
                 radio=actor.features.radio,
                 voi=builder.voi_matrices(sc, base_of(name)[1]) if kw.get("voi", True)
                 else None, com_prior=actor.com_prior).eval()
    arrays = rx.named_arrays(m)
    scales = rx.stored_scales(arrays, meta)
    assert scales == pytest.approx({k: float(getattr(actor.features, k))
                                    for k in ("x_scale", "p_scale", "u_scale")})
    rx.load_parameters(twin, arrays, dead=dead)
    for k, v in actor.state_dict().items():
        b = k.split(".")[0]
        if b not in dead or k.startswith(f"{b}.{len(getattr(actor, b)) - 1}."):
            assert torch.equal(twin.state_dict()[k], v), k  # verbatim
    feeds = ex.probe_states(actor, 256, seed=2)
    sess = ex._session(m)
    use = {i.name for i in sess.get_inputs()}
    got = sess.run(["a_com", "a_ctrl"], {k: v for k, v in feeds.items() if k in use})
    with torch.no_grad():
        a_com, a_ctrl = twin(**{k: torch.from_numpy(v) for k, v in feeds.items() if k in use})
    np.testing.assert_allclose(got[0], a_com.numpy(), atol=1e-5, rtol=0)
    scale = np.maximum(np.abs(a_ctrl.numpy()).max(axis=1, keepdims=True), 1e-6)
    assert (np.abs(got[1] - a_ctrl.numpy()) / scale).max() <= 1e-4


def test_a_wrong_graph_is_not_written(tmp_path, monkeypatch):
    sc, actor = actor_for("L5-N5-M5")
    orig = ex.ActorGraph.shift

    def off(self, n_in):  # the CSI feature's offset lost
        c = orig(self, n_in)
        c[self.o_csi:self.o_csi + self.D * self.L] = 0.0
        return c

    monkeypatch.setattr(ex.ActorGraph, "shift", off)
    with pytest.raises(ex.ExportMismatchError, match="does not compute the actor"):
        ex.export_actor(actor, tmp_path / "a.onnx", sc, {"algo": "gca"})
    assert not (tmp_path / "a.onnx").exists()


def _model_of(w):
    f = onnx.TensorProto.FLOAT
    g = onnx.helper
    inputs = [g.make_tensor_value_info(n, f, None) for n in ("x_hat", "P", "u_prev", "csi",
                                                             "aoi")]
    graph = g.make_graph(w.g.nodes, "k", inputs,
                         [g.make_tensor_value_info("a_ctrl", f, None)], w.g.inits)
    m = g.make_model(graph, opset_imports=[g.make_opsetid("", ex.OPSET)])
    m.ir_version = ex.IR_VERSION
    return m


def test_kappa_in_the_graph_is_the_success_probability_for_any_positive_gain():
    """½ + ½ erf(z/√2) of the graph (the shipped form, ``kappa="erf"``) against float64
    1 − ε(γ) (wncs.channel), gains from
    10⁻⁴⁵ to 10³⁸: within float32 rounding (6·10⁻⁸ absolute) plus what the float32
    argument moves, 1e-6 relative in z; exactly the torch actor's float32 κ̂ on the
    decade gains of the scenarios."""
    sc, actor = actor_for("L5-N5-M5")
    n = sc.D * sc.L
    g = np.concatenate([10.0 ** np.linspace(-45, 38, 4000), 10.0 ** np.arange(-10, 0),
                        [0.0]])
    g = np.resize(g, (len(g) + n - 1) // n * n).astype(np.float32)
    B = len(g) // n
    feeds = {k: np.zeros((B, *v.shape[1:]), np.float32)
             for k, v in ex.probe_states(actor, 1).items()}
    feeds["csi"] = g.reshape(B, sc.D, sc.L)
    w = ex.ActorGraph(actor)
    w.model()
    sess = ex._session(ex.with_outputs(_model_of(w), [w.kappa_e]))
    e = sess.run([w.kappa_e], feeds)[0].ravel().astype(np.float64)
    kap = 0.5 + 0.5 * e
    eps = np.finfo(np.float32).eps
    with np.errstate(divide="ignore"):  # gain 0: z = −∞
        gamma = snr(g.astype(np.float64), sc.p_max_dbm, sc.noise_dbm)
        ref = success_probability(gamma, sc.rate, sc.blocklength)
        # the slope of Φ(z) bounds what float32 rounding of the argument can move
        h = g.astype(np.float64) * (1 + 4 * eps)
        slope = np.abs(success_probability(snr(h, sc.p_max_dbm, sc.noise_dbm), sc.rate,
                                           sc.blocklength) - ref)
    assert np.all(np.isfinite(kap)) and kap.min() >= 0.0 and kap.max() <= 1.0
    assert np.all(np.abs(kap - ref) <= 2 * eps + 30 * slope + 1e-6 * ref)
    assert np.all(np.diff(kap[:4000]) >= -2 * eps)  # monotone in the gain
    with torch.no_grad():
        t = actor.features.kappa_hat(torch.from_numpy(feeds["csi"])).numpy().ravel()
    dec = np.isin(g, np.float32(10.0 ** np.arange(-10, 0)))
    np.testing.assert_allclose(kap[dec], t[dec], atol=2 * eps, rtol=0)
    assert kap[g == 0].max() == 0.0 and kap[g >= 1e-6].min() == 1.0


def _graph_kappa(actor, sc, gains, kappa="table"):
    """κ̂ = ½ + ½e of the written graph for float32 ``gains`` (1-D), in float64."""
    n = sc.D * sc.L
    g = np.resize(gains, (len(gains) + n - 1) // n * n).astype(np.float32)
    B = len(g) // n
    feeds = {k: np.zeros((B, *v.shape[1:]), np.float32)
             for k, v in ex.probe_states(actor, 1).items()}
    feeds["csi"] = g.reshape(B, sc.D, sc.L)
    w = ex.ActorGraph(actor, kappa)
    w.model()
    sess = ex._session(ex.with_outputs(_model_of(w), [w.kappa_e]))
    e = sess.run([w.kappa_e], feeds)[0].ravel().astype(np.float64)
    return g, 0.5 + 0.5 * e, feeds


def _success_f64(sc, g):
    with np.errstate(divide="ignore"):  # gain 0: z = −∞
        return success_probability(snr(g.astype(np.float64), sc.p_max_dbm, sc.noise_dbm),
                                   sc.rate, sc.blocklength)


def test_kappa_table_is_the_success_probability_within_its_stated_bound(monkeypatch):
    """``kappa="table"``: κ̂ of the graph (the table gathered at ln g) against float64
    1 − ε(γ) (wncs.channel) on float32 gains from 10⁻⁴⁵ to 10³⁸, densest where it rises:
    within the bound ``kappa_table`` states (and the metadata records), which it nearly
    reaches; exactly 0 at gain 0 and 1 from 10⁻⁶ up, monotone; a table of 1/64 the cells
    misses that bound, so the check can fail; the erf chain on the same gains is within
    10⁻⁶; an exported table graph computes the actor and records the bound."""
    sc, actor = actor_for("L5-N5-M5")
    radio = actor.features.radio
    lo, inv_h, table, err = ex.kappa_table(radio)
    hi = lo + len(table) / inv_h
    rng = np.random.default_rng(4)
    u = np.concatenate([np.linspace(lo - 0.5, hi + 0.5, 300_000),
                        rng.uniform(lo, hi, 100_000)])
    g = np.concatenate([np.exp(u), 10.0 ** np.linspace(-45, 38, 4000),
                        10.0 ** np.arange(-10, 0), [0.0]])
    g, kap, _ = _graph_kappa(actor, sc, g)
    ref = _success_f64(sc, g)
    d = np.abs(kap - ref)
    assert 5e-6 < err < 1e-4
    assert d.max() <= err and d.max() > err / 4
    assert kap[g == 0].max() == 0.0 and kap[g >= 1e-6].min() == 1.0
    order = np.argsort(g, kind="stable")
    assert np.all(np.diff(kap[order]) >= 0)
    # coarser: a bound 64× as wide, and errors beyond the fine table's bound
    monkeypatch.setattr(ex, "KAPPA_CELLS", ex.KAPPA_CELLS // 64)
    ex.kappa_table.cache_clear()
    try:
        coarse = ex.kappa_table(radio)
        g2, kap2, _ = _graph_kappa(actor, sc, g)
        d2 = np.abs(kap2 - _success_f64(sc, g2))
        assert d2.max() > err and d2.max() <= coarse[3]
    finally:
        monkeypatch.undo()
        ex.kappa_table.cache_clear()
    g3, kap3, _ = _graph_kappa(actor, sc, g, "erf")
    assert np.abs(kap3 - _success_f64(sc, g3)).max() <= 1e-6
    model, _ = ex.actor_graph(actor, "table")
    assert sum(n.op_type == "Gather" for n in model.graph.node) == 1
    assert not any(n.op_type == "Erf" for n in model.graph.node)
    ex.check_against_actor(model, actor, ex.probe_states(actor, 256, seed=3))
    with pytest.raises(ValueError, match="not one of"):
        ex.actor_graph(actor, "lut")


@pytest.mark.parametrize("name", ["L10-N10-M10", "L20-N20-M20"])
def test_turns_mask_threshold_is_the_torch_actors_to_the_last_bit(name):
    """The turns mask compares the largest gain with ``half_gain``: on float32 gains within
    ±4,096 ulps of it, and at the scenario's gain levels, the graph's mask is the torch
    actor's (κ̂ > ½ through its erf chain) exactly."""
    sc, actor = actor_for(name, control="turns", prior="alt")
    g_star = np.float32(ex.half_gain(actor.features))
    bits = np.int64(g_star.view(np.int32)) + np.arange(-4096, 4097)
    near = bits.astype(np.int32).view(np.float32)
    levels = np.asarray(sc.gains, np.float32)
    gains = np.concatenate([near, levels])
    n = len(gains)
    feeds = {k: np.repeat(v, n, axis=0) for k, v in ex.probe_states(actor, 1).items()}
    feeds["csi"] = np.full((n, sc.D, sc.L), 1e-12, np.float32)
    feeds["csi"][:, sc.M:, 0] = gains[:, None]  # every actuator's best channel
    feeds["aoi"] = np.ones((n, sc.D), np.float32)
    model, _ = ex.actor_graph(actor)
    sess = ex._session(ex.with_outputs(model, [ex.MASK]))
    got = sess.run([ex.MASK], feeds)[0]
    with torch.no_grad():
        ref = actor.turn_mask(torch.from_numpy(feeds["csi"]), torch.from_numpy(feeds["aoi"]))
    np.testing.assert_array_equal(got, ref.numpy())
    assert got[:4097].max() == 0.0 and got[4097:8193].min() == 1.0  # the step is past g*
    # κ̂ crosses ½ there in float64 too (within the float32 erf chain's rounding)
    assert abs(_success_f64(sc, np.array([g_star]))[0] - 0.5) < 1e-5


# ---------------------------------------------------------------------- the shipped actors
@pytest.mark.parametrize("path", sorted(MODELS.glob("gca-*.onnx")), ids=lambda p: p.stem)
def test_every_shipped_actor_is_rebuilt_by_the_training_builder(path):
    """training.builder makes each shipped actor again from its stored config (including one
    that predates fields added since): the rebuilt actor gives the file's outputs on
    rollout, random and edge states, and writing it again gives the file's graph."""
    model = onnx.load(str(path))
    actor, sc, meta, rebuilt = rx.rebuild(model, path.name)
    assert actor.control_output == meta["control_output"]
    feeds = rx.verification_states(path, sc, episodes=1, n_random=256, n_edge=128)
    old = rx._run(rx._session(model), feeds, ["a_com", "a_ctrl"])
    with torch.no_grad():
        t = {k: torch.from_numpy(v) for k, v in feeds.items() if k != "aoi" or actor.use_aoi}
        a_com, a_ctrl = actor(**t)
    rx.compare(old, {"a_com": a_com.numpy(), "a_ctrl": a_ctrl.numpy()}, 1e-4, path.name)
    again, dead = ex.actor_graph(actor)
    assert dead == [b for b in meta.get(ex.DEAD_KEY, "").split(",") if b]
    new = rx._run(rx._session(again), feeds, ["a_com", "a_ctrl"])
    assert all(np.array_equal(old[k], new[k]) for k in old)  # same parameters, same graph


@pytest.mark.parametrize("path", sorted(MODELS.glob("gca-*.onnx")), ids=lambda p: p.stem)
def test_shipped_actor_keeps_the_interface_and_its_metadata(path):
    """SPEC §3 inputs and outputs with their shapes, opset ≥ 17, the metadata the service
    checks, the training config and the record of the re-export; fewer nodes run than the
    graph it came from, fewer where the turns mask was computed from κ̂."""
    model = onnx.load(str(path))
    meta = {p.key: p.value for p in model.metadata_props}
    K, M, N, L = (int(meta[k]) for k in "KMNL")
    shapes = {v.name: [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]
              for v in [*model.graph.input, *model.graph.output]}
    assert shapes == {"x_hat": ["B", K], "P": ["B", K, K], "u_prev": ["B", N],
                      "csi": ["B", M + N, L], "aoi": ["B", M + N],
                      "a_com": ["B", M + N, L], "a_ctrl": ["B", N]}
    assert [o.name for o in model.graph.output] == ["a_com", "a_ctrl"]
    assert model.opset_import[0].version >= 17
    check_model_metadata(meta, load(scenario_path(meta["scenario"])), path.name)
    assert set(SIZES) <= set(meta) and meta["interface"] == "wncs-actor-1"
    assert meta["mapping"] == "gca" and meta["knowledge"] == "success"
    assert json.loads(meta["config"])["scenario"].endswith(f"{meta['scenario']}.json")
    assert len(meta["reexported_from_sha256"]) == 64
    if meta["control_output"] == "turns":  # onnxruntime's Inverse of the scaled system
        assert meta["solver"] == "inverse:jacobi"
        inv = [n for n in model.graph.node if n.op_type == "Inverse"]
        assert len(inv) == 1 and inv[0].domain == ex.ORT_DOMAIN
    assert {o.domain for o in model.opset_import} <= {"", ex.ORT_DOMAIN}
    # no more nodes run than in the graphs they were re-exported from; fewer with turns,
    # whose mask no longer reduces κ̂
    run = rx.node_counts(path)["run"]
    before = PREVIOUS_GRAPH_NODES[meta["scenario"]]
    assert run < before if meta["control_output"] == "turns" else run <= before
    assert ex.KAPPA_KEY not in meta and not any(n.op_type == "Gather"
                                                for n in model.graph.node)


def test_reexporting_a_shipped_actor_reproduces_it_exactly(tmp_path):
    """A file written by training.export holds the trained parameters verbatim: its
    re-export computes the same outputs to the bit, and keeps every metadata key."""
    src = MODELS / "gca-L10-N10-M10.onnx"
    out = tmp_path / src.name
    rep = rx.reexport(src, out, episodes=2)
    assert rep["checks"]["onnx"]["mask_differs"] == 0
    assert 0.05 < rep["checks"]["onnx"]["mask_on_fraction"] < 0.95
    assert rep["checks"]["onnx"]["a_ctrl_max_rel"] == 0.0
    assert rep["checks"]["onnx"]["a_com_max_abs"] == 0.0
    m_old = {p.key: p.value for p in onnx.load(str(src)).metadata_props}
    m_new = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    added = {"reexported_from_sha256", "reexport_git_commit"}
    assert {k: m_new[k] for k in m_old if k not in added} == \
        {k: v for k, v in m_old.items() if k not in added}
    assert m_new["reexported_from_sha256"] == rx.sha256(src)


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
    with monkeypatch.context() as m:  # the sa_aoi loss rates ignored: LQR base gain
        m.setattr(builder, "modified_lqr", lambda *a: type("Sol", (), {"converged": False})())
        with pytest.raises(rx.ReexportError, match="does not reproduce"):
            rx.reexport(src, out, episodes=2)
    assert not out.exists()
    model = onnx.load(str(src))
    drop = next(i for i in model.graph.initializer if i.name == "actor.ctrl_branch.3.weight")
    model.graph.initializer.remove(drop)
    with pytest.raises(rx.ReexportError, match="not in the model.*ctrl_branch.3.weight"):
        rx.rebuild(model)
