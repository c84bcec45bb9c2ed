"""ONNX export of an actor (SPEC §3 interface) with its metadata, and the model check.

Inputs (float32): ``x_hat`` [B, K], ``P`` [B, K, K], ``u_prev`` [B, N], ``csi``
[B, M+N, L] raw linear gains, and ``aoi`` [B, M+N] when trained with the AoI
state. Outputs: ``a_com`` (sigmoid, before κ) and ``a_ctrl`` [B, N] in actuator
units. Normalisation and output scaling are inside the graph; κ, matching and
masking are not. Opset 17 (LayerNormalization).

The graph is written node by node from the actor's modules (:class:`ActorGraph`), not
traced: onnxruntime at batch 1 pays for every node it runs, so the graph computes the
policy of :class:`training.policies.Actor` with as few run-time nodes as it can. The
affine parts of the input normalisation are folded into the first layers' weights, the
parts with a logarithm share one Log, κ̂ = 1 − ε(γ) enters as erf(z/√2) (κ̂ = ½ + ½ erf,
the ½ folded into its consumers; a table of κ̂ gathered at the cell of ln g,
:func:`kappa_table`, is the alternative ``kappa="table"``: 5 nodes fewer, no faster on
the shipped actors, within 5.7·10⁻⁵ of 1 − ε(γ) where the erf chain is within 10⁻⁶), the
``turns`` mask compares the largest gain with the torch actor's κ̂ = ½ threshold
(:func:`half_gain`), the ``subset``/``turns`` system is solved by onnxruntime's Inverse
operator (domain com.microsoft: such a file runs on onnxruntime, not on every ONNX
runtime) instead of the actor's unrolled Newton–Schulz steps, the VoI quadratic forms
are Gemms, the prior's
broadcast over channels is a column block of the output layer, and a branch whose
output layer is zero is a constant. The trained parameters are stored as they were
trained (initializers ``actor.<state_dict key>``) and the folded weights are constant
subgraphs of them, which onnxruntime evaluates once when it loads the model; so a file
can be rebuilt into the torch actor (``training.reexport``). Every export is checked
against the torch module on probe states (:func:`check_against_actor`) and nothing is
written when the two disagree.
"""

from __future__ import annotations

import functools
import json
import math
import subprocess
from functools import cached_property
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper, numpy_helper
from torch import nn

from wncs.channel import success_probability
from wncs.modelmeta import ModelMismatchError, check_model_metadata
from wncs.policies import TURN_PRIORITY

from .policies import BINARY_MASKS, X_CLAMP, jacobi_scaled

OPSET = 17
IR_VERSION = 9
MASK = "turn_mask"  # the ``turns`` output's actuator mask (B, N), a named tensor of the graph
DEAD_KEY = "dead_branches"  # metadata: branches whose output layer is zero (not stored)
SCALES_KEY = "input_scales"  # metadata: the input scales, when no live branch holds them
KAPPA_KEY = "kappa_hat"  # metadata: how the graph computes κ̂ and its bound against 1 − ε(γ)
KAPPA_FORMS = ("erf", "table")  # κ̂ by its erf chain (shipped) or gathered from a table
SOLVERS = ("newton_schulz", "inverse")  # the subset/turns solve
ORT_DOMAIN = "com.microsoft"  # onnxruntime's contrib operators (Inverse)
LN10, LN2 = math.log(10.0), math.log(2.0)
FOLD_LIMIT = 1 << 16
"""Extra weights (floats) a linear form may cost to save run-time nodes: the symlog split
into two Relu'd halves (doubles the first layers' x̂, P, u columns) and the VoI as one
Gemm on [x̂, vec P] (K²·(K·M + N) weights)."""
__all__ = ["export_actor", "actor_graph", "check_against_actor", "load_checked",
           "ModelMismatchError", "ExportMismatchError", "git_commit"]


class ExportMismatchError(ValueError):
    """The written graph does not compute the torch actor's outputs; nothing was written."""


def git_commit(root=None) -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                             cwd=root or Path(__file__).resolve().parents[1], timeout=10)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


# ---------------------------------------------------------------------- κ̂ by table
KAPPA_CELLS = 1 << 16
"""Cells of the κ̂ table over the gains where 1 − ε(γ) rises from 10⁻⁹ to 1 − 10⁻⁹."""
KAPPA_TAIL = 1e-9


def _success(radio, u):
    """1 − ε(γ) in float64 at ln-gains ``u`` (wncs.channel, paper eq. 3)."""
    snr_, rate, bl = radio
    with np.errstate(divide="ignore"):  # γ → 0: z → −∞
        return success_probability(np.exp(np.asarray(u, np.float64)) * snr_, rate, bl)


@functools.cache
def kappa_table(radio: tuple) -> tuple[float, float, np.ndarray, float]:
    """(lo, 1/h, e, max_err): κ̂(g) = ½ + ½ e[clip(⌊(ln g − lo)/h⌋, 0, n − 1)].

    The n = KAPPA_CELLS cells of width h span ln g ∈ [lo, lo + n h], where 1 − ε(γ)
    rises from KAPPA_TAIL to 1 − KAPPA_TAIL; the first and last cells also take every
    gain below and above. A cell holds the midpoint of the values of 1 − ε(γ) at its
    edges (rounded to float32 through e = 2κ̂ − 1), which for a monotone function is
    the value nearest to all of them. ``max_err`` bounds |κ̂ − (1 − ε(γ))| for every
    float32 gain: half the largest rise over a cell, the tails, the float32 rounding of
    e, and the largest slope times what float32 rounding of ln g and of the cell
    arithmetic can move a gain (2⁻²² |ln g| + 2⁻²² n h).
    """
    u = np.linspace(math.log(1e-30), math.log(3.4e38), 400_001)
    k = _success(radio, u)
    lo, hi = u[k <= KAPPA_TAIL].max(), u[k >= 1 - KAPPA_TAIL].min()
    n = KAPPA_CELLS
    edges = np.linspace(lo, hi, n + 1)
    ke = _success(radio, edges)
    e = (ke[:-1] + ke[1:] - 1.0).astype(np.float32)  # 2 · midpoint − 1
    h = (hi - lo) / n
    slope = float(np.max(np.diff(ke)) / h)
    err = max(float(np.max(np.diff(ke))) / 2, KAPPA_TAIL) + 2.0 ** -24 + slope * (
        2.0 ** -22 * max(abs(lo), abs(hi)) + 2.0 ** -22 * n * h)
    return float(lo), float(1 / h), e, err


def half_gain(features) -> float:
    """The largest float32 gain g with κ̂(g) ≤ ½ in the torch actor's float32 erf form
    (Features.kappa_hat): κ̂ > ½ exactly for the gains above it (the turns mask)."""
    def above(bits):
        g = torch.from_numpy(np.asarray(bits, np.int32).view(np.float32))
        with torch.no_grad():
            return features.kappa_hat(g).numpy() > 0.5

    lo, hi = 0, int(np.float32(np.inf).view(np.int32)) - 1  # positive float32 bit patterns
    if above([lo])[0] or not above([hi])[0]:
        raise ValueError("κ̂ does not cross ½ over the float32 gains")
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if above([mid])[0] else (mid, hi)
    near = np.arange(hi - (1 << 14), hi + (1 << 14), dtype=np.int64)
    if not np.array_equal(above(near), near >= hi):
        raise ValueError("κ̂ > ½ is not monotone in the gain near its threshold")
    return float(np.int32(hi - 1).view(np.float32))


# ---------------------------------------------------------------------- graph writing
class _Graph:
    """Nodes and initializers; every node has one output, named uniquely."""

    def __init__(self):
        self.nodes: list = []
        self.inits: list = []
        self._n = 0

    def _name(self, hint: str) -> str:
        self._n += 1
        return f"{hint}_{self._n}"

    def const(self, value, hint: str = "c", dtype=np.float32) -> str:
        name = self._name(hint)
        self.inits.append(numpy_helper.from_array(np.asarray(value, dtype=dtype), name))
        return name

    def ints(self, values) -> str:
        return self.const(values, "i", np.int64)

    def named(self, name: str, value) -> str:
        self.inits.append(numpy_helper.from_array(np.array(value, order="C"), name))
        return name

    def op(self, op_type: str, *inputs: str, out: str | None = None, **attrs) -> str:
        out = out or self._name(op_type.lower())
        self.nodes.append(helper.make_node(op_type, list(inputs), [out], **attrs))
        return out


def _linears(seq) -> list[int]:
    return [i for i, m in enumerate(seq) if isinstance(m, nn.Linear)]


class ActorGraph:
    """The ONNX graph of one :class:`training.policies.Actor` (see the module docstring).

    Features are written when first used (a constant branch needs none), in the order
    [symlog(x̂/x_s, P/p_s, u/u_s) or its two halves, ln CSI, ln(1 + AoI), ln(VoI + 10⁻³),
    2κ̂ − 1]; ``blocks`` maps them to the columns of the actor's feature vector.
    """

    def __init__(self, actor, kappa: str = "erf", solver: str = "inverse"):
        if kappa not in KAPPA_FORMS:
            raise ValueError(f"kappa '{kappa}' is not one of {KAPPA_FORMS}")
        if solver not in SOLVERS:
            raise ValueError(f"solver '{solver}' is not one of {SOLVERS}")
        self.kappa, self.solver = kappa, solver
        self.actor = actor.eval()
        self.g = _Graph()
        self.sd = {k: v.detach().cpu().numpy() for k, v in actor.state_dict().items()}
        a = actor
        self.K, self.M, self.N, self.L = a.K, a.M, a.N, a.L
        self.D = a.M + a.N
        self.nA = a.K + a.K * a.K + a.N
        self.dead: list[str] = []
        ft = a.features
        # offsets of the actor's feature vector (Features.forward)
        self.o_csi = self.nA
        self.o_aoi = self.o_csi + self.D * self.L
        self.o_kap = self.o_aoi + (self.D if ft.use_aoi else 0)
        self.o_voi = self.o_kap + (self.D * self.L if ft.radio is not None else 0)
        first = sum(self.sd[f"{p}.{_linears(getattr(a, p))[0]}.weight"].shape[0]
                    for p in ("com_branch", "ctrl_branch", "trunk")
                    if getattr(a, p, None) is not None)
        self.split = self.nA * (first + 2 * self.nA) <= FOLD_LIMIT

    # ------------------------------------------------------------------ parameters
    def param(self, key: str) -> str:
        """A trained parameter or stored buffer, verbatim, as initializer ``actor.<key>``."""
        name = "actor." + key
        if not any(i.name == name for i in self.g.inits):
            self.g.named(name, self.sd[key])
        return name

    def buf(self, key: str) -> np.ndarray:
        return self.sd[key].astype(np.float64)

    # ------------------------------------------------------------------ features
    @cached_property
    def s(self) -> str:
        """[x̂, vec P, u_prev] (B, K + K² + N)."""
        g = self.g
        Pf = g.op("Reshape", "P", g.ints([-1, self.K * self.K]))
        return g.op("Concat", "x_hat", Pf, "u_prev", axis=1)

    @cached_property
    def scales(self) -> str:
        """(x_s, …, p_s, …, u_s, …) (K + K² + N), a constant of the stored scales."""
        g, K, N = self.g, self.K, self.N
        parts = [g.op("Expand", self.param(f"features.{k}"), g.ints([n]))
                 for k, n in (("x_scale", K), ("p_scale", K * K), ("u_scale", N))]
        return g.op("Concat", *parts, axis=0)

    @cached_property
    def cf(self) -> str:
        return self.g.op("Reshape", "csi", self.g.ints([-1, self.D * self.L]))

    @cached_property
    def symlog(self) -> str:
        """sign(y)·ln(1 + |y|), y = s / scales (B, K + K² + N): the unsplit form."""
        g = self.g
        y = g.op("Div", self.s, self.scales)
        return g.op("Mul", g.op("Sign", y), g.op("Log", g.op("Add", g.op("Abs", y),
                                                              g.const(1.0))))

    @cached_property
    def split_y(self) -> str:
        """[y, −y] (B, 2(K + K² + N)): its Relu'd halves give symlog(y) = l⁺ − l⁻."""
        g = self.g
        Dg = g.op("Mul", g.const(np.eye(self.nA)), g.op("Reciprocal", self.scales))
        return g.op("MatMul", self.s, g.op("Concat", Dg, g.op("Neg", Dg), axis=1))

    @cached_property
    def logs(self) -> tuple[str, list]:
        """One Log of [symlog halves, CSI, AoI, VoI weights] with per-part floors and
        offsets, and the blocks it feeds (width, kind, actor columns, scale)."""
        g, ft, nA, D, DL = self.g, self.actor.features, self.nA, self.D, self.D * self.L
        parts, floor, offset, blocks = [], [], [], []

        def part(t, width, lo, off, *block):
            parts.append(t)
            floor.append(np.full(width, lo))
            offset.append(np.full(width, off))
            blocks.append(block)

        if self.split:
            parts.append(self.split_y)
            floor.append(np.zeros(2 * nA))
            offset.append(np.ones(2 * nA))
            blocks += [(nA, "copy", 0, 1.0), (nA, "neg", 0, 1.0)]
        # (ln g / ln 10 + 5.5) / 3
        self.o_ln_csi = sum(len(f) for f in floor)
        part(self.cf, DL, 1e-30, 0.0, DL, "copy", self.o_csi, 1 / (3 * LN10))
        if ft.use_aoi:  # ln(1 + max(AoI, 0)) / 2
            part("aoi", D, 0.0, 1.0, D, "copy", self.o_aoi, 0.5)
        if ft.use_voi:  # (lv − mean lv) / 4, lv = ln(v + 10⁻³)
            part(self.voi_w, D, 0.0, 0.0, D, "center", self.o_voi, 0.25)
        x = parts[0] if len(parts) == 1 else g.op("Concat", *parts, axis=1)
        x = g.op("Max", x, g.const(np.concatenate(floor)))
        off = np.concatenate(offset)
        if off.any():
            x = g.op("Add", x, g.const(off))
        return g.op("Log", x), blocks

    @cached_property
    def kappa_e(self) -> str:
        """e = 2κ̂ − 1 (B, (M+N)·L), κ̂ = 1 − ε(γ) of every pair (paper eq. 3).

        ``kappa="erf"``: e = erf(z/√2), z/√2 = (ln a − r ln 2) / √((2/l)(1 − a⁻²) + ε),
        a = 1 + g·P/σ² (Features.kappa_hat with the constants gathered; ε = 2 ln²2 · 10⁻³⁰
        keeps its floor), 11 nodes. ``kappa="table"``: gathered from :func:`kappa_table` at
        the cell of ln g (the CSI block of the shared Log), 6 nodes."""
        g = self.g
        if self.kappa == "table":
            DL = self.D * self.L
            lo, inv_h, table, _ = kappa_table(self.actor.features.radio)
            lg = g.op("Slice", self.logs[0], g.ints([self.o_ln_csi]),
                      g.ints([self.o_ln_csi + DL]), g.ints([1]))
            cell = g.op("Mul", g.op("Sub", lg, g.const(lo)), g.const(inv_h))
            idx = g.op("Cast", g.op("Clip", cell, g.const(0.0), g.const(len(table) - 1.0)),
                       to=TensorProto.INT64)
            return g.op("Gather", g.const(table), idx, axis=0)
        snr, rate, bl = self.actor.features.radio
        a = g.op("Add", g.op("Mul", self.cf, g.const(snr)), g.const(1.0))
        num = g.op("Sub", g.op("Log", a), g.const(rate * LN2))
        var = g.op("Mul", g.op("Sub", g.const(1.0), g.op("Pow", a, g.const(-2.0))),
                   g.const(2.0 / bl))
        den = g.op("Sqrt", g.op("Add", var, g.const(2 * LN2 ** 2 * 1e-30)))
        return g.op("Erf", g.op("Div", num, den))

    @cached_property
    def voi_w(self) -> str:
        """clip(v, 0, 10³⁰) + 10⁻³ (B, M+N): the one-slot value of each device's delivery
        (Features.voi_values) on x̂ and P clipped to ±X_CLAMP."""
        g, K, M, N, nA = self.g, self.K, self.M, self.N, self.nA
        C, S = self.buf("features.vC"), self.buf("features.vS")
        Vd, H, hden = self.buf("features.vV"), self.buf("features.vH"), self.buf("features.vden")
        Hn = H / np.sqrt(hden)[:, None]  # v_a = (x̂ Hᵀ)² / den = (x̂ Hnᵀ)²
        lo, hi = g.const(-X_CLAMP), g.const(X_CLAMP)
        if nA * (K * M + N) + nA * (M + N) <= FOLD_LIMIT:
            # v_s,m = (P c_m)ᵀ S (P c_m) = Σᵢ λᵢ (uᵢᵀ P c_m)², S = U Λ Uᵀ; den_m = c_mᵀ P c_m + V_m
            lam, U = np.linalg.eigh((S + S.T) / 2)
            WY = np.zeros((nA, K * M + N))
            WY[K:K + K * K, :K * M] = np.einsum("ki,mj->kjim", U, C).reshape(K * K, K * M)
            WY[:K, K * M:] = Hn.T
            Sig = np.zeros((K * M + N, M + N))
            Sig[:K * M, :M] = np.kron(lam[:, None], np.eye(M))
            Sig[K * M:, M:] = np.eye(N)
            Wd = np.zeros((nA, M + N))
            Wd[K:K + K * K, :M] = np.einsum("mk,mj->kjm", C, C).reshape(K * K, M)
            sc = g.op("Clip", self.s, lo, hi)
            Y = g.op("MatMul", sc, g.const(WY))
            nv = g.op("MatMul", g.op("Mul", Y, Y), g.const(Sig))
            den = g.op("Gemm", sc, g.const(Wd), g.const(np.concatenate([Vd, np.ones(N)])))
            v = g.op("Div", nv, den)
        else:
            Ct = g.const(C.T)
            PC = g.op("MatMul", g.op("Clip", "P", lo, hi), Ct)  # (B, K, M)
            ax = g.ints([1])
            num = g.op("ReduceSum", g.op("Mul", PC, g.op("MatMul", g.const(S), PC)), ax,
                       keepdims=0)
            den = g.op("Add", g.op("ReduceSum", g.op("Mul", PC, Ct), ax, keepdims=0),
                       g.const(Vd))
            xa = g.op("MatMul", g.op("Clip", "x_hat", lo, hi), g.const(Hn.T))
            v = g.op("Concat", g.op("Div", num, den), g.op("Mul", xa, xa), axis=1)
        return g.op("Add", g.op("Clip", v, g.const(0.0), g.const(1e30)), g.const(1e-3))

    @cached_property
    def features(self) -> tuple[str, list]:
        """The feature tensor (B, F') and its blocks (width, kind, actor columns, scale)."""
        g, ft = self.g, self.actor.features
        parts, blocks = [], []
        if not self.split:
            parts.append(self.symlog)
            blocks.append((self.nA, "copy", 0, 1.0))
        lg, b = self.logs
        parts.append(lg)
        blocks += b
        if ft.radio is not None:  # κ̂ = ½ + ½e
            parts.append(self.kappa_e)
            blocks.append((self.D * self.L, "copy", self.o_kap, 0.5))
        f = parts[0] if len(parts) == 1 else g.op("Concat", *parts, axis=1)
        return f, blocks

    def shift(self, n_in: int) -> np.ndarray:
        """The actor's features minus their folded linear part: 5.5/3 on ln CSI, ½ on κ̂."""
        c = np.zeros(n_in)
        c[self.o_csi:self.o_csi + self.D * self.L] = 5.5 / 3
        if self.actor.features.radio is not None:
            c[self.o_kap:self.o_kap + self.D * self.L] = 0.5
        return c

    # ------------------------------------------------------------------ layers
    def fold_first(self, W: str, b: str, blocks, shift) -> tuple[str, str]:
        """Weights and bias over the graph's features from the trained ones (a constant
        subgraph): the columns of each block taken, negated, centred or scaled, and the
        bias plus W · ``shift``."""
        g, cols = self.g, []
        for width, kind, start, scale, *more in blocks:
            Wb = g.op("Slice", W, g.ints([start]), g.ints([start + width]), g.ints([1]))
            if kind == "neg":
                Wb = g.op("Neg", Wb)
            elif kind == "center":
                Wb = g.op("Sub", Wb, g.op("ReduceMean", Wb, axes=[1], keepdims=1))
            if more:  # a second column range added with its own scale (cascade a ⊙ κ̂)
                s2, sc2 = more
                W2 = g.op("Slice", W, g.ints([s2]), g.ints([s2 + width]), g.ints([1]))
                Wb = g.op("Add", Wb, g.op("Mul", W2, g.const(sc2)))
            if scale != 1.0:
                Wb = g.op("Mul", Wb, g.const(scale))
            cols.append(Wb)
        Wf = cols[0] if len(cols) == 1 else g.op("Concat", *cols, axis=1)
        if np.any(shift):
            b = g.op("Add", b, g.op("MatMul", W, g.const(shift)))
        return Wf, b

    def mlp(self, prefix: str, x: str, blocks=None, last=None):
        """Gemm / LayerNormalization / Relu for the modules of ``prefix`` (a Sequential);
        the first Linear over the graph's features (``blocks``); ``last(x, W, b)`` writes
        the final Linear instead of a Gemm and returns what it wrote."""
        g, seq = self.g, getattr(self.actor, prefix)
        lin = _linears(seq) or [-1]
        for i, m in enumerate(seq):
            key = f"{prefix}.{i}"
            if isinstance(m, nn.Linear):
                W, b = self.param(f"{key}.weight"), self.param(f"{key}.bias")
                if i == lin[0] and blocks is not None:
                    W, b = self.fold_first(W, b, blocks, self.shift(m.in_features))
                if i == lin[-1] and last is not None:
                    x = last(x, W, b)
                else:
                    x = g.op("Gemm", x, W, b, transB=1)
            elif isinstance(m, nn.LayerNorm):
                x = g.op("LayerNormalization", x, self.param(f"{key}.weight"),
                         self.param(f"{key}.bias"), axis=-1, epsilon=float(m.eps))
            elif isinstance(m, nn.ReLU):
                x = g.op("Relu", x)
            elif not isinstance(m, nn.Identity):
                raise TypeError(f"{key}: no ONNX form for {type(m).__name__}")
        return x

    def is_dead(self, prefix: str) -> bool:
        """The branch's output layer is zero: its output is its bias, whatever the input."""
        seq = getattr(self.actor, prefix, None)
        return seq is not None and not np.any(self.sd[f"{prefix}.{_linears(seq)[-1]}.weight"])

    def last_bias(self, prefix: str) -> str:
        return self.param(f"{prefix}.{_linears(getattr(self.actor, prefix))[-1]}.bias")

    # ------------------------------------------------------------------ scheduling
    def prior_logits(self) -> str:
        """logit of the teacher's matching weight over its per-plant maximum (B, M+N)."""
        g, a, M, N = self.g, self.actor, self.M, self.N
        lo = 1e-6
        if a.com_prior == "voi":
            w = self.voi_w
        elif a.com_prior == "alt":  # sensors AoI + 1, actuators 10³ + AoI when owed, else 0
            ac = g.op("Max", "aoi", g.const(0.0))
            w = g.op("Where", self.owed,
                     g.op("Add", ac, g.const([1.0] * M + [TURN_PRIORITY] * N)), g.const(0.0))
            lo = 1e-8
        else:
            w = g.op("Add", g.op("Max", "aoi", g.const(0.0)), g.const(1.0))
        q = g.op("Clip", g.op("Div", w, g.op("ReduceMax", w, axes=[1], keepdims=1)),
                 g.const(lo), g.const(1.0 - 1e-6))
        return g.op("Log", g.op("Div", q, g.op("Sub", g.const(1.0), q)))

    @cached_property
    def owed(self) -> str:
        """AoI > ½ for the actuators (owed a command), true for the sensors (B, M+N)."""
        g, M, N = self.g, self.M, self.N
        return g.op("Greater", "aoi", g.const([-np.inf] * M + [0.5] * N))

    def expand_channels(self) -> np.ndarray:
        """(M+N)·L × (M+N): the prior's per-device logit broadcast over channels."""
        return np.kron(np.eye(self.D), np.ones((self.L, 1)))

    @cached_property
    def com_logits(self) -> str | None:
        """(B, n_com) scheduling logits, the prior's included; None without a head."""
        a, g = self.actor, self.g
        if a.shared:
            return None if a.com_head is None else g.op(
                "Gemm", self.trunk, self.param("com_head.weight"), self.param("com_head.bias"),
                transB=1)
        if a.com_branch is None:
            return None
        if a.com_prior and self.is_dead("com_branch"):
            self.dead.append("com_branch")
            return g.op("Gemm", self.prior_logits(), g.const(self.expand_channels()),
                        self.last_bias("com_branch"), transB=1)
        last = None
        if a.com_prior:
            def last(x, W, b):  # [h, prior] through [W, E]
                return g.op("Gemm", g.op("Concat", x, self.prior_logits(), axis=1),
                            g.op("Concat", W, g.const(self.expand_channels()), axis=1), b,
                            transB=1)
        return self.mlp("com_branch", *self.features, last)

    @cached_property
    def a_flat(self) -> str:
        return self.g.op("Sigmoid", self.com_logits)

    @cached_property
    def trunk(self) -> str:
        return self.mlp("trunk_act", self.mlp("trunk", *self.features))

    def a_com(self) -> None:
        g, a = self.g, self.actor
        if self.com_logits is None:
            g.op("ConstantOfShape", g.op("Shape", "csi"), out="a_com",
                 value=helper.make_tensor("zero", TensorProto.FLOAT, [1], [0.0]))
        elif len(a.com) == 2:
            g.op("Reshape", self.a_flat, g.ints([-1, *a.com]), out="a_com")
        else:
            g.op("Identity", self.a_flat, out="a_com")

    # ------------------------------------------------------------------ control
    def ctrl_in(self) -> tuple[str, list]:
        """The control branch's input and its blocks: [features, a, a ⊙ e] with the cascade
        (a ⊙ κ̂ = ½a + ½ a ⊙ e)."""
        a, g = self.actor, self.g
        f, blocks = self.features
        if not a.cascade:
            return f, blocks
        fd, n = a.features.dim, a.n_com
        parts = [f, self.a_flat]
        if a.cascade_kappa:
            parts.append(g.op("Mul", self.a_flat, self.kappa_e))
            blocks = blocks + [(n, "copy", fd, 1.0, fd + n, 0.5), (n, "copy", fd + n, 0.5)]
        else:
            blocks = blocks + [(n, "copy", fd, 1.0)]
        return g.op("Concat", *parts, axis=1), blocks

    def ctrl_h(self, last=None):
        """The control branch's (or head's) output (B, n_ctrl); ``last(x, W, b)`` may write
        the output layer (see :meth:`mlp`)."""
        a, g = self.actor, self.g
        last = last or (lambda x, W, b: g.op("Gemm", x, W, b, transB=1))
        if a.shared:
            return last(self.trunk, self.param("ctrl_head.weight"), self.param("ctrl_head.bias"))
        return self.mlp("ctrl_branch", *self.ctrl_in(), last)

    def split_heads(self, x, W, b) -> tuple[str, str]:
        """``subset``: the output layer's rows as two Gemms, N schedule logits and the N·K
        gain residual."""
        g, N = self.g, self.N
        res = []
        for lo, hi in ((0, N), (N, N + N * self.K)):
            sl = [g.ints([lo]), g.ints([hi]), g.ints([0])]
            res.append(g.op("Gemm", x, g.op("Slice", W, *sl), g.op("Slice", b, *sl),
                            transB=1))
        return tuple(res)

    def gain_matrix(self) -> np.ndarray:
        """G (N·K, N): Σ_k g_nk t_nk x_k = (t ⊙ tile(x̂)) G, the ``gain`` residual."""
        gs = self.buf("g_scale")
        G = np.zeros((self.N * self.K, self.N))
        for n in range(self.N):
            G[n * self.K:(n + 1) * self.K, n] = gs[n]
        return G

    def residual_terms(self, h: str) -> str:
        """tanh(h) ⊙ tile(x̂) (B, N·K): with :meth:`gain_matrix` the gain correction's x̂ term."""
        g = self.g
        return g.op("Mul", g.op("Tanh", h), g.op("Tile", "x_hat", g.ints([1, self.N])))

    def solve(self, p: str, binary: bool) -> str:
        """z = M(p)⁻¹ (p ⊙ H x̂) (B, N), M(p) = diag(p) Gs diag(p) + diag(1 − p) =
        p_c ⊙ (p_r ⊙ Gs − I) + I; for binary p on the Jacobi-scaled system,
        M̃(p) = (p pᵀ) ⊙ (G̃ − I) + I (G̃ has a unit diagonal), z scaled back by the caller
        (``z_scale``). ``solver="inverse"``: onnxruntime's batched Inverse (LU, operator
        domain com.microsoft), one node; ``"newton_schulz"``: the actor's Newton–Schulz
        steps (policies.py, trained with), 3 nodes a step. M(p) is symmetric positive
        definite for every p (policies.masked_spectrum), so both solve the same system."""
        g, N, a = self.g, self.N, self.actor
        Gs, H = self.buf("Gs"), self.buf("Hs")
        eye, c = np.eye(N), a.solve_c
        pc = g.op("Unsqueeze", p, g.ints([2]))
        pr = g.op("Unsqueeze", p, g.ints([1]))
        if binary:
            Gs, d = jacobi_scaled(Gs)
            H = H / d[:, None]
            np.fill_diagonal(Gs, 0.0)
            Mp = g.op("Add", g.op("Mul", g.op("Mul", pc, pr), g.const(Gs)), g.const(eye))
        else:
            Mp = g.op("Add", g.op("Mul", pc, g.op("Sub", g.op("Mul", pr, g.const(Gs)),
                                                    g.const(eye))), g.const(eye))
        if self.solver == "inverse":  # onnxruntime's batched LU inverse, one node
            X = g.op("Inverse", Mp)
            self.g.nodes[-1].domain = ORT_DOMAIN
        else:  # X₁ = 2c I − c² M, then X ← X (2I − M X)
            X = g.op("Add", g.op("Mul", Mp, g.const(-c * c)), g.const(2 * c * eye))
            two = g.const(2 * eye)
            for _ in range(a.solve_iters - 1):
                X = g.op("MatMul", X, g.op("Sub", two, g.op("MatMul", Mp, X)))
        b = g.op("Mul", pc, g.op("Unsqueeze", g.op("MatMul", "x_hat", g.const(H.T)),
                                  g.ints([2])))
        return g.op("Reshape", g.op("MatMul", X, b), g.ints([-1, N]))

    def z_scale(self, binary: bool) -> np.ndarray:
        return 1 / jacobi_scaled(self.buf("Gs"))[1] if binary else np.ones(self.N)

    def turn_mask(self) -> str:
        """(AoI > ½) ∧ (max_l κ̂ > ½) over the actuators, float (B, N); κ̂ > ½ is a gain
        above :func:`half_gain` (the float32 κ̂ of the torch actor is monotone there)."""
        g, M, D = self.g, self.M, self.D
        gmax = g.op("ReduceMax", "csi", axes=[2], keepdims=0)
        usable = g.op("Greater", gmax, g.const(half_gain(self.actor.features)))
        sl = g.op("Slice", g.op("And", usable, self.owed), g.ints([M]), g.ints([D]),
                  g.ints([1]))
        return g.op("Cast", sl, to=TensorProto.FLOAT, out=MASK)

    def follow_mask(self) -> str:
        """max_l a_com ⊙ (κ̂ > ½) > ½ over the actuators, float (B, N): the actuators the
        scheduling branch marks (policies.Actor.follow_mask)."""
        g, M, D, L = self.g, self.M, self.D, self.L
        a = g.op("Slice", g.op("Reshape", self.a_flat, g.ints([-1, D, L])), g.ints([M]),
                 g.ints([D]), g.ints([1]))
        usable = g.op("Greater", g.op("Slice", "csi", g.ints([M]), g.ints([D]), g.ints([1])),
                      g.const(half_gain(self.actor.features)))
        amax = g.op("ReduceMax", g.op("Where", usable, a, g.const(0.0)), axes=[2], keepdims=0)
        return g.op("Cast", g.op("Greater", amax, g.const(0.5)), to=TensorProto.FLOAT, out=MASK)

    def a_ctrl(self) -> None:
        a, g, N, K = self.actor, self.g, self.N, self.K
        co = a.control_output
        F = self.buf("F")
        dead = (not a.shared and co in ("gain", "residual") + BINARY_MASKS
                and self.is_dead("ctrl_branch"))
        if dead:
            self.dead.append("ctrl_branch")
            b = self.last_bias("ctrl_branch")
        out = "a_ctrl"
        if co == "fixed":
            g.op("MatMul", "x_hat", g.const(-F.T), out=out)
        elif co == "linear":  # u_s h: u_s folded into the output layer
            us = g.const(self.buf("u_scale"))
            self.ctrl_h(lambda x, W, b_: g.op("Gemm", x, g.op("Mul", W, us), g.op("Mul", b_, us),
                                              transB=1, out=out))
        elif co == "tanh":
            g.op("Mul", g.op("Tanh", self.ctrl_h()), g.const(self.buf("u_max")), out=out)
        elif co == "residual":  # −F x̂ + u_s tanh(h)
            us = self.buf("u_scale")
            if dead:
                g.op("Gemm", "x_hat", g.const(-F.T), g.op("Mul", g.op("Tanh", b), g.const(us)),
                     out=out)
            else:
                t = g.op("Tanh", self.ctrl_h())
                W = np.vstack([-F.T, us * np.eye(N)])
                g.op("MatMul", g.op("Concat", "x_hat", t, axis=1), g.const(W), out=out)
        elif co == "gain":  # −(F + g ⊙ tanh(h)) x̂
            if dead:
                dF = g.op("Mul", g.const(self.buf("g_scale")),
                          g.op("Tanh", g.op("Reshape", b, g.ints([N, K]))))
                Ft = g.op("Neg", g.op("Transpose", g.op("Add", g.const(F), dF), perm=[1, 0]))
                g.op("MatMul", "x_hat", Ft, out=out)
            else:
                W = np.vstack([-F.T, -self.gain_matrix()])
                r = self.residual_terms(self.ctrl_h())
                g.op("MatMul", g.op("Concat", "x_hat", r, axis=1), g.const(W), out=out)
        elif co in ("subset",) + BINARY_MASKS:  # −z − g ⊙ tanh(h) x̂, z the masked solve
            binary = co in BINARY_MASKS
            if binary:
                p = self.turn_mask() if co == "turns" else self.follow_mask()
                hg = None if dead else self.ctrl_h()
            else:
                hp, hg = self.ctrl_h(self.split_heads)
                p = g.op("Sigmoid", hp)
            z = self.solve(p, binary)
            zs = -np.diag(self.z_scale(binary))
            if dead:
                dF = g.op("Mul", g.const(self.buf("g_scale")),
                          g.op("Tanh", g.op("Reshape", b, g.ints([N, K]))))
                W = g.op("Concat", g.const(zs), g.op("Neg", g.op("Transpose", dF, perm=[1, 0])),
                         axis=0)
                g.op("MatMul", g.op("Concat", z, "x_hat", axis=1), W, out=out)
            else:
                W = np.vstack([zs, -self.gain_matrix()])
                r = self.residual_terms(hg)
                g.op("MatMul", g.op("Concat", z, r, axis=1), g.const(W), out=out)
        else:
            raise ValueError(f"control output '{co}' has no ONNX form")

    # ------------------------------------------------------------------ the model
    def model(self) -> onnx.ModelProto:
        a = self.actor
        self.a_ctrl()
        self.a_com()
        f = TensorProto.FLOAT
        K, N, D, L = self.K, self.N, self.D, self.L
        inputs = [helper.make_tensor_value_info("x_hat", f, ["B", K]),
                  helper.make_tensor_value_info("P", f, ["B", K, K]),
                  helper.make_tensor_value_info("u_prev", f, ["B", N]),
                  helper.make_tensor_value_info("csi", f, ["B", D, L])]
        if a.use_aoi:
            inputs.append(helper.make_tensor_value_info("aoi", f, ["B", D]))
        com = list(a.com) if a.com else [D, L]
        outputs = [helper.make_tensor_value_info("a_com", f, ["B", *com]),
                   helper.make_tensor_value_info("a_ctrl", f, ["B", N])]
        graph = helper.make_graph(self.g.nodes, "wncs_actor", inputs, outputs, self.g.inits)
        opsets = [helper.make_opsetid("", OPSET)]
        if any(n.domain == ORT_DOMAIN for n in self.g.nodes):
            opsets.append(helper.make_opsetid(ORT_DOMAIN, 1))
        model = helper.make_model(graph, opset_imports=opsets,
                                  producer_name="wncs-edge training.export")
        model.ir_version = IR_VERSION
        return model


def actor_graph(actor, kappa: str = "erf", solver: str = "inverse"
                ) -> tuple[onnx.ModelProto, list[str]]:
    """The ONNX model of ``actor`` (no metadata) and the branches left out as constant;
    ``kappa``: how κ̂ is computed (:meth:`ActorGraph.kappa_e`), ``solver``: how the
    ``subset``/``turns`` system is solved (:meth:`ActorGraph.solve`)."""
    with torch.no_grad():
        w = ActorGraph(actor, kappa, solver)
        return w.model(), w.dead


# ---------------------------------------------------------------------- checks
def probe_states(actor, n: int = 384, seed: int = 0) -> dict:
    """float32 inputs for the export check: random states over many decades, CSI at the
    gain levels 10⁻¹⁰…10⁻¹ and log-uniform in 10⁻¹⁴…10², and edge cases (P = 0, x̂ = 0,
    gains 0, 10⁻⁴⁰, 10³⁰, AoI 0)."""
    rng = np.random.default_rng(seed)
    K, N, D, L = actor.K, actor.N, actor.M + actor.N, actor.L
    mag = lambda lo, hi, *shape: 10.0 ** rng.uniform(lo, hi, (n, *shape))  # noqa: E731
    x = rng.standard_normal((n, K)) * mag(-3, 3, 1)
    R = rng.standard_normal((n, K, K))
    P = R @ R.transpose(0, 2, 1) / K * mag(-3, 3, 1, 1)
    u = rng.standard_normal((n, N)) * mag(-2, 2, 1)
    csi = np.where(rng.random((n, D, L)) < 0.5, 10.0 ** rng.integers(-10, 0, (n, D, L)),
                   mag(-14, 2, D, L))
    aoi = rng.integers(0, 13, (n, D)).astype(np.float64)
    e = min(8, n // 8)
    P[:e] = 0.0
    x[:e // 2] = 0.0
    csi[e:2 * e].flat[::3] = 0.0
    csi[2 * e:3 * e].flat[::2] = 1e-40
    csi[3 * e:4 * e].flat[::5] = 1e30
    aoi[4 * e:5 * e] = 0.0
    out = {"x_hat": x, "P": P, "u_prev": u, "csi": csi}
    if actor.use_aoi:
        out["aoi"] = aoi
    return {k: v.astype(np.float32) for k, v in out.items()}


def _session(model: onnx.ModelProto):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.log_severity_level = 3
    return ort.InferenceSession(model.SerializeToString(), opts,
                                providers=["CPUExecutionProvider"])


def with_outputs(model: onnx.ModelProto, names) -> onnx.ModelProto:
    """A copy of ``model`` with the named graph tensors as extra float outputs."""
    m = onnx.ModelProto()
    m.CopyFrom(model)
    for n in names:
        m.graph.output.append(helper.make_tensor_value_info(n, TensorProto.FLOAT, None))
    return m


def check_against_actor(model: onnx.ModelProto, actor, feeds: dict | None = None,
                        atol_com: float = 1e-5, rtol_ctrl: float = 1e-4) -> dict:
    """Max differences of the graph against the torch actor; :class:`ExportMismatchError`
    past the tolerances (a_com absolute, a_ctrl relative to each state's largest command,
    floor 10⁻⁶; the ``turns`` mask exactly)."""
    feeds = probe_states(actor) if feeds is None else feeds
    turns = actor.control_output in BINARY_MASKS
    sess = _session(with_outputs(model, [MASK]) if turns else model)
    names = ["a_com", "a_ctrl"] + ([MASK] if turns else [])
    use = {i.name for i in sess.get_inputs()}
    got = dict(zip(names, sess.run(names, {k: v for k, v in feeds.items() if k in use}),
                   strict=True))
    with torch.no_grad():
        t = {k: torch.from_numpy(v) for k, v in feeds.items() if k != "aoi" or actor.use_aoi}
        a_com, a_ctrl = actor(**t)
        ref = {"a_com": a_com.numpy(), "a_ctrl": a_ctrl.numpy()}
        if turns:
            ref[MASK] = actor.control_mask(a_com, t["csi"], t.get("aoi")).numpy()
    d_com = float(np.abs(got["a_com"] - ref["a_com"]).max())
    scale = np.maximum(np.abs(ref["a_ctrl"]).max(axis=1, keepdims=True), 1e-6)
    d_ctrl = float((np.abs(got["a_ctrl"] - ref["a_ctrl"]) / scale).max())
    res = {"a_com_max_abs": d_com, "a_ctrl_max_rel": d_ctrl, "states": len(ref["a_com"])}
    if turns:
        res["mask_differs"] = int((got[MASK] != ref[MASK]).any(axis=1).sum())
    if not (d_com <= atol_com and d_ctrl <= rtol_ctrl and not res.get("mask_differs")):
        raise ExportMismatchError(f"the ONNX graph does not compute the actor: {res}")
    return res


def export_actor(actor, path, scenario, metadata: dict, kappa: str = "erf",
                 solver: str = "inverse") -> Path:
    """Write ``actor`` to ``path`` (ONNX, opset 17) with metadata; runs ``onnx.checker`` and
    :func:`check_against_actor`, and writes nothing when either fails.

    metadata: at least ``algo``, ``mapping``, ``knowledge``, ``seed``, ``episodes``,
    ``eval_J``; scenario name, hash and sizes and the git commit are added here, and
    ``dead_branches`` when a branch is a constant (``input_scales`` when none reads the
    features, so that :mod:`training.reexport` can still rebuild the actor), and
    ``kappa_hat`` (``table:<cells>:max_err=<bound>``, :func:`kappa_table`) when the graph
    holds the κ̂ table (``kappa="table"``).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sc = scenario
    model, dead = actor_graph(actor, kappa, solver)
    meta = {"scenario": sc.name, "scenario_hash": sc.content_hash(), "K": sc.K, "M": sc.M,
            "N": sc.N, "L": sc.L, "git_commit": git_commit(), "interface": "wncs-actor-1"}
    meta.update(metadata)
    meta.pop(DEAD_KEY, None)
    meta.pop(SCALES_KEY, None)
    if dead:
        meta[DEAD_KEY] = ",".join(dead)
    meta.pop(KAPPA_KEY, None)
    if any(n.op_type == "Gather" for n in model.graph.node):
        meta[KAPPA_KEY] = (f"table:{KAPPA_CELLS}:max_err="
                           f"{kappa_table(actor.features.radio)[3]:.2g}")
    held = {i.name for i in model.graph.initializer}
    if "actor.features.x_scale" not in held:  # no live branch reads the features
        meta[SCALES_KEY] = json.dumps({k: float(getattr(actor.features, k))
                                       for k in ("x_scale", "p_scale", "u_scale")})
    for k, v in meta.items():
        p = model.metadata_props.add()
        p.key, p.value = str(k), str(v)
    onnx.checker.check_model(model, full_check=True)
    check_against_actor(model, actor)
    onnx.save(model, str(path))
    return path


def load_checked(path, scenario):
    """An onnxruntime session for ``path``; :class:`ModelMismatchError` for another scenario."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    meta = dict(sess.get_modelmeta().custom_metadata_map)
    check_model_metadata(meta, scenario, Path(path).name)
    return sess, meta
