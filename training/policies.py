"""Actor and twin critics of GCA-DRL and the DRL baselines (torch).

The actor is the whole policy up to κ, matching and masking: it takes the raw MDP
state (x̂ (B, K), P (B, K, K), u_rx(t−1) (B, N), linear CSI (B, M+N, L), optional
AoI (B, M+N)) and does its own input normalisation (symlog-scaled x̂, P and u,
log10 CSI, log1p AoI) and output scaling, so that the exported ONNX graph is the
policy (STYLE item 6).

Scheduling outputs by algorithm (``training.algos``): gca (M+N, L) sigmoid weights;
td3_prio and single_td3 ``prio`` (M+N,) priorities; single_td3 ``thresh`` (M+N, L);
``round`` (L,); td3_ctrl none (a zero (M+N, L) placeholder in the export).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from wncs.policies import TURN_PRIORITY

LN10 = math.log(10.0)
BINARY_MASKS = ("turns", "follow")  # control outputs that solve over a binary actuator mask
X_CLAMP = 1e6  # the analytic critic baseline is evaluated on x̂ clamped here (float32 range)


def symlog(x):
    """sign(x)·log(1 + |x|): asinh-like compression of heavy tails, exportable to ONNX."""
    return torch.sign(x) * torch.log1p(torch.abs(x))


def mlp(n_in: int, hidden, n_out: int, layernorm: bool) -> nn.Sequential:
    """Linear → (LayerNorm) → ReLU for every hidden width, then a linear output layer."""
    layers: list[nn.Module] = []
    for h in hidden:
        layers.append(nn.Linear(n_in, h))
        if layernorm:
            layers.append(nn.LayerNorm(h))
        layers.append(nn.ReLU())
        n_in = h
    layers.append(nn.Linear(n_in, n_out))
    return nn.Sequential(*layers)


class Features(nn.Module):
    """Raw state → normalised feature vector (B, F); scales are buffers, exported with the graph.

    x̂ → symlog(x̂ / x_scale), P → symlog(P / p_scale), u_prev → symlog(u / u_scale),
    CSI → (log10 g + 5.5) / 3, AoI → log1p(AoI) / 2.
    """

    def __init__(self, K, M, N, L, x_scale=1.0, p_scale=1.0, u_scale=1.0, use_aoi=False,
                 radio=None, voi=None):
        super().__init__()
        self.K, self.M, self.N, self.L = K, M, N, L
        self.use_aoi = use_aoi
        # radio = (P_max/σ² linear, b/l, l): adds κ̂ = 1 − ε(γ) of every pair as a feature
        self.radio = None if radio is None else tuple(float(v) for v in radio)
        self.register_buffer("x_scale", torch.tensor(float(x_scale)))
        self.register_buffer("p_scale", torch.tensor(float(p_scale)))
        self.register_buffer("u_scale", torch.tensor(float(u_scale)))
        self.dim = K + K * K + N + (M + N) * L + ((M + N) if use_aoi else 0)
        if self.radio is not None:
            self.dim += (M + N) * L
        # voi = dict(C, S, V, B, A, R): log value of information per device as a feature
        self.use_voi = voi is not None
        if voi is not None:
            f32 = torch.float32
            S = torch.as_tensor(voi["S"], dtype=f32)
            self.register_buffer("vC", torch.as_tensor(voi["C"], dtype=f32))
            self.register_buffer("vS", S)
            self.register_buffer("vV", torch.as_tensor(np.diag(voi["V"]).copy(), dtype=f32))
            B_, A_ = voi["B"], voi["A"]
            self.register_buffer("vH", torch.as_tensor(B_.T @ voi["S"] @ A_, dtype=f32))
            bsb = np.einsum("kn,kj,jn->n", B_, voi["S"], B_) + np.diag(voi["R"])
            self.register_buffer("vden", torch.as_tensor(bsb, dtype=f32))
            self.dim += M + N

    def voi_values(self, x_hat, P):
        """One-slot value of each device's delivery (wncs.policies.ValueOfInformation)."""
        PC = P @ self.vC.T
        den = torch.einsum("mk,bkm->bm", self.vC, PC) + self.vV
        v_s = torch.einsum("bkm,kj,bjm->bm", PC, self.vS, PC) / den
        v_a = (x_hat @ self.vH.T) ** 2 / self.vden
        return torch.clamp(torch.cat([v_s, v_a], dim=1), 0.0, 1e30)

    def kappa_hat(self, csi):
        """Success probability Φ(z) of every (device, channel) pair (paper eq. 3), float32."""
        snr, rate, blocklength = self.radio
        g = csi * snr
        disp = (1.0 - (1.0 + g) ** -2) * (1.0 / math.log(2.0)) ** 2
        z = (torch.log1p(g) / math.log(2.0) - rate) / torch.sqrt(disp / blocklength + 1e-30)
        return 0.5 * (1.0 + torch.erf(z / math.sqrt(2.0)))

    def forward(self, x_hat, P, u_prev, csi, aoi=None):
        B = x_hat.shape[0]
        parts = [
            symlog(x_hat / self.x_scale),
            symlog(P.reshape(B, -1) / self.p_scale),
            symlog(u_prev / self.u_scale),
            (torch.log(torch.clamp(csi, min=1e-30)) / LN10 + 5.5).reshape(B, -1) / 3.0,
        ]
        if self.use_aoi:
            parts.append(torch.log1p(torch.clamp(aoi, min=0.0)) / 2.0)
        if self.radio is not None:
            parts.append(self.kappa_hat(csi).reshape(B, -1))
        if self.use_voi:
            x = torch.clamp(x_hat, -X_CLAMP, X_CLAMP)
            lv = torch.log(self.voi_values(x, torch.clamp(P, -X_CLAMP, X_CLAMP)) + 1e-3)
            parts.append((lv - lv.mean(dim=1, keepdim=True)) / 4.0)
        return torch.cat(parts, dim=1)


class Actor(nn.Module):
    """Dual-branch actor: scheduling branch → sigmoid a_com, control branch → a_ctrl (B, N).

    Parameters
    ----------
    com : tuple or None
        Shape of a_com (``training.algos.Algorithm.com_shape``), None for no scheduling head.
    control_output : str
        ``linear`` u = u_scale·h; ``tanh`` u = u_max·tanh(h); ``residual``
        u = −F x̂ + u_scale·tanh(h); ``gain`` u = −(F + g_scale ⊙ tanh(H(s))) x̂;
        ``fixed`` u = −F x̂ (no control branch: td3_prio+lqr / +modified_lqr);
        ``subset`` a soft schedule-aware LQR: the branch predicts which actuators the
        matching will schedule, p ∈ (0, 1)^N, and u = −G(p)⁻¹ (p ⊙ H x̂) − (g_scale ⊙
        tanh(H_res)) x̂ with G(p) = diag(p) Gs diag(p) + diag(1 − p), Gs = R + β BᵀSB,
        H = β BᵀSA — at binary p exactly sa_lqr over the predicted set, solved in
        the graph by a Newton–Schulz inverse (ONNX has no linear solve; see
        :func:`solve_plan`);
        ``turns`` (with the ``alt`` prior) the same solve over the actuators alt_aoi
        schedules, which the graph computes exactly from the AoI and κ̂ (owed a
        command and a channel with κ̂ > 0.5), plus the gain residual of ``gain``; the
        mask is binary, so the solve runs on the Jacobi-scaled system
        (:func:`jacobi_scaled`), which needs fewer steps;
        ``follow`` the same solve over the actuators the scheduling branch marks: a_com
        above ½ on a channel with κ̂ > ½ (:meth:`follow_mask`), so the commands follow
        the actor's own matching wherever it departs from a teacher's turns.
    cascade : bool
        The control branch sees [features, a_com] (gradient flows into the scheduling branch).
    shared : bool
        single_td3: one trunk with both heads instead of two branches.
    F : tensor (N, K)
        Base gain of ``residual``, ``gain`` and ``fixed``.
    g_scale : tensor (N, K)
        Bound of the gain correction of ``gain``.
    com_prior : {None, "voi", "aoi", "alt"}
        gca only: a_com = σ(logit(q) + h), q the teacher's matching weight per device
        over its per-plant maximum — (v_d + 10⁻³)/max for the value-of-information
        teacher (needs ``voi``), (AoI_d + 1)/max for sa_aoi (needs ``use_aoi``),
        alt_aoi's weights (sensors AoI + 1, actuators 10³ + AoI when owed a command,
        else 0) for ``alt`` — broadcast over channels, clipped to [10⁻⁶, 1 − 10⁻⁶]
        (``alt``: a zero weight to 10⁻⁸, below the matching's drop threshold); h is the scheduling
        branch, whose output layer starts at zero, so the actor starts at the
        teacher's matching and learns a correction of it.
    """

    def __init__(self, K, M, N, L, *, com, control_output="linear", cascade=True,
                 layernorm=True, hidden=(300, 200, 100), use_aoi=False, shared=False,
                 x_scale=1.0, p_scale=1.0, u_scale=1.0, u_max=100.0, F=None, g_scale=None,
                 subset=None, radio=None, voi=None, com_prior=None):
        super().__init__()
        self.K, self.M, self.N, self.L = K, M, N, L
        self.com = tuple(com) if com is not None else None
        self.n_com = math.prod(self.com) if self.com else 0
        self.control_output = control_output
        self.cascade = bool(cascade and self.com is not None and not shared)
        self.shared = shared
        self.use_aoi = use_aoi
        self.features = Features(K, M, N, L, x_scale, p_scale, u_scale, use_aoi, radio, voi)
        if com_prior not in (None, "voi", "aoi", "alt"):
            raise ValueError(f"com_prior '{com_prior}' unknown (voi, aoi, alt)")
        if com_prior and (self.com is None or len(self.com) != 2 or shared):
            raise ValueError("com_prior needs the gca scheduling branch (M+N, L)")
        if (com_prior == "voi" and voi is None) or (com_prior in ("aoi", "alt") and not use_aoi):
            raise ValueError(f"com_prior '{com_prior}' needs the "
                             f"{'voi feature' if com_prior == 'voi' else 'aoi input'}")
        if control_output == "turns" and (not use_aoi or radio is None or subset is None):
            raise ValueError("control_output 'turns' needs the aoi input, the κ̂ feature "
                             "(radio) and subset=(Gs, H)")
        if control_output == "follow" and (radio is None or subset is None or com is None
                                           or len(com) != 2 or shared):
            raise ValueError("control_output 'follow' needs the gca scheduling branch "
                             "(M+N, L), the κ̂ feature (radio) and subset=(Gs, H)")
        self.com_prior = com_prior
        # the cascade also passes a_com ⊙ κ̂ (the matching weights) when κ̂ is a feature
        self.cascade_kappa = bool(self.cascade and radio is not None and len(self.com) == 2)
        self.detach_cascade = False  # behaviour-cloning pretraining keeps the branches apart
        self.register_buffer("u_scale", torch.tensor(float(u_scale)))
        self.register_buffer("u_max", torch.tensor(float(u_max)))
        F = torch.zeros(N, K) if F is None else torch.as_tensor(F, dtype=torch.float32)
        self.register_buffer("F", F.clone())
        g = torch.ones(N, K) if g_scale is None else torch.as_tensor(g_scale, dtype=torch.float32)
        self.register_buffer("g_scale", g.clone())
        if subset is not None:
            self.register_buffer("Gs", torch.as_tensor(subset[0], dtype=torch.float32))
            self.register_buffer("Hs", torch.as_tensor(subset[1], dtype=torch.float32))
        elif control_output == "subset":
            raise ValueError("control_output 'subset' needs subset=(Gs, H)")
        # constants of the graph's solve, fixed by Gs here (a state_dict carries the same Gs);
        # I as a buffer is a graph constant, torch.eye(n) in forward an EyeLike at run time
        self.register_buffer("eye_n", torch.eye(N), persistent=False)
        # a binary mask (``turns``, ``follow``) solves the Jacobi-scaled system
        # (:func:`jacobi_scaled`), ``subset`` Gs's own
        binary = control_output in BINARY_MASKS
        self.solve_c, self.solve_iters = (
            solve_plan(jacobi_scaled(subset[0])[0] if binary else subset[0], binary=binary)
            if control_output in ("subset",) + BINARY_MASKS else (0.0, 0))
        self.sched_logits = None  # last predicted schedule logits (subset), for the aux loss
        n_ctrl = {"gain": N * K, "turns": N * K, "follow": N * K, "fixed": 0,
                  "subset": N + N * K}.get(control_output, N)
        self.n_ctrl = n_ctrl
        fd = self.features.dim
        if shared:
            self.trunk = mlp(fd, hidden[:-1], hidden[-1], layernorm)
            self.trunk_act = nn.Sequential(nn.LayerNorm(hidden[-1]) if layernorm
                                           else nn.Identity(), nn.ReLU())
            self.com_head = nn.Linear(hidden[-1], self.n_com) if self.n_com else None
            self.ctrl_head = nn.Linear(hidden[-1], n_ctrl) if n_ctrl else None
            last = self.ctrl_head
        else:
            self.com_branch = mlp(fd, hidden, self.n_com, layernorm) if self.n_com else None
            n_in = fd + (self.n_com if self.cascade else 0) + \
                (self.n_com if self.cascade_kappa else 0)
            self.ctrl_branch = mlp(n_in, hidden, n_ctrl, layernorm) if n_ctrl else None
            last = self.ctrl_branch[-1] if n_ctrl else None
        if self.com_prior:  # the scheduling branch starts as a zero correction of the prior
            nn.init.zeros_(self.com_branch[-1].weight)
            nn.init.zeros_(self.com_branch[-1].bias)
        if last is not None and control_output in ("gain", "residual") + BINARY_MASKS:
            # start exactly at the base gain
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)
        if last is not None and control_output == "subset":
            with torch.no_grad():  # the gain residual starts at zero
                last.weight[N:].zero_()
                last.bias[N:].zero_()

    def forward(self, x_hat, P, u_prev, csi, aoi=None):
        """Raw float32 state → (a_com (B, *com) in [0, 1], a_ctrl (B, N) in actuator units)."""
        B = x_hat.shape[0]
        f = self.features(x_hat, P, u_prev, csi, aoi)
        if self.shared:
            z = self.trunk_act(self.trunk(f))
            logits = self.com_head(z) if self.com_head is not None else None
            h = self.ctrl_head(z) if self.ctrl_head is not None else None
        else:
            logits = self.com_branch(f) if self.com_branch is not None else None
            if self.com_prior:
                logits = logits + self.prior_logits(x_hat, P, aoi)
            h = None
            if self.ctrl_branch is not None:
                g = f
                if self.cascade:
                    a = torch.sigmoid(logits)
                    a = a.detach() if self.detach_cascade else a
                    g = torch.cat([f, a], dim=1)
                    if self.cascade_kappa:
                        kap = self.features.kappa_hat(csi).reshape(B, -1)
                        g = torch.cat([g, a * kap], dim=1)
                h = self.ctrl_branch(g)
        if logits is None:
            a_com = x_hat.new_zeros((B, self.M + self.N, self.L))
        else:
            a_com = torch.sigmoid(logits).reshape((B,) + self.com)
        return a_com, self._control(h, x_hat, self.control_mask(a_com, csi, aoi))

    def control_mask(self, a_com, csi, aoi=None):
        """The binary actuator mask of ``turns`` or ``follow`` (B, N), else None."""
        if self.control_output == "turns":
            return self.turn_mask(csi, aoi)
        if self.control_output == "follow":
            return self.follow_mask(a_com, csi)
        return None

    def follow_mask(self, a_com, csi):
        """The actuators the scheduling branch marks: a_com > ½ on some channel with
        κ̂ > ½ — float (B, N), without gradient (the matching is not differentiable)."""
        M = self.M
        usable = self.features.kappa_hat(csi)[:, M:] > 0.5
        a = torch.where(usable, a_com[:, M:].detach(), torch.zeros_like(a_com[:, M:]))
        return (torch.amax(a, dim=2) > 0.5).float()

    def turn_mask(self, csi, aoi):
        """The actuators alt_aoi schedules: owed a command (AoI > 0) and a channel with
        κ̂ > 0.5 — float (B, N), computed in the graph (wncs.policies.AlternatingAoI)."""
        M = self.M
        owed = (aoi[:, M:] > 0.5).float()
        usable = (torch.amax(self.features.kappa_hat(csi)[:, M:], dim=2) > 0.5).float()
        return owed * usable

    def prior_logits(self, x_hat, P, aoi):
        """logit of the teacher's normalised matching weight, (B, (M+N)·L)."""
        B = x_hat.shape[0]
        lo = 1e-6
        if self.com_prior == "voi":
            x = torch.clamp(x_hat, -X_CLAMP, X_CLAMP)
            w = self.features.voi_values(x, torch.clamp(P, -X_CLAMP, X_CLAMP)) + 1e-3
        elif self.com_prior == "alt":
            a = torch.clamp(aoi, min=0.0)
            M = self.M
            act = torch.where(a[:, M:] > 0.5, TURN_PRIORITY + a[:, M:], torch.zeros_like(a[:, M:]))
            w = torch.cat([a[:, :M] + 1.0, act], dim=1)
            lo = 1e-8  # an actuator that waits stays below the matching's drop threshold
        else:
            w = torch.clamp(aoi, min=0.0) + 1.0
        q = torch.clamp(w / torch.amax(w, dim=1, keepdim=True), lo, 1.0 - 1e-6)
        lg = torch.log(q) - torch.log1p(-q)
        return lg[:, :, None].expand(B, self.M + self.N, self.L).reshape(B, -1)

    def _control(self, h, x_hat, mask=None):
        co = self.control_output
        if co == "linear":
            return self.u_scale * h
        if co == "tanh":
            return self.u_max * torch.tanh(h)
        if co == "residual":
            return -x_hat @ self.F.T + self.u_scale * torch.tanh(h)
        if co == "gain":
            Fs = self.F + self.g_scale * torch.tanh(h.reshape(-1, self.N, self.K))
            return -torch.einsum("bnk,bk->bn", Fs, x_hat)
        if co in ("subset",) + BINARY_MASKS:  # sa_lqr over a (predicted) set + a gain residual
            N, K = self.N, self.K
            if co == "subset":
                self.sched_logits = h[:, :N]
                p, h = torch.sigmoid(h[:, :N]), h[:, N:]
                z = newton_schulz_solve(_masked_system(self.Gs, p, self.eye_n),
                                        p * (x_hat @ self.Hs.T), self.solve_c,
                                        self.solve_iters, self.eye_n)
            else:  # binary p: the Jacobi-scaled system, z = z̃ / d (z̃ is 0 off the set)
                p = mask
                d = torch.sqrt(torch.diagonal(self.Gs))
                Gt, Ht = self.Gs / (d[:, None] * d[None, :]), self.Hs / d[:, None]
                z = newton_schulz_solve(_masked_system(Gt, p, self.eye_n), p * (x_hat @ Ht.T),
                                        self.solve_c, self.solve_iters, self.eye_n) / d
            dF = self.g_scale * torch.tanh(h.reshape(-1, N, K))
            return -z - torch.einsum("bnk,bk->bn", dF, x_hat)
        return -x_hat @ self.F.T  # fixed


def _masked_system(Gs, p, eye=None):
    """diag(p) Gs diag(p) + diag(1 − p) (B, N, N): at binary p the subset's system, identity
    rows elsewhere (wncs.lqr.SubsetGain); no diag_embed, which ONNX opset 17 lacks."""
    eye = torch.eye(Gs.shape[0], dtype=p.dtype) if eye is None else eye
    return p[:, :, None] * Gs[None] * p[:, None, :] + (1.0 - p)[:, :, None] * eye[None]


def jacobi_scaled(Gs) -> tuple[np.ndarray, np.ndarray]:
    """(G̃, d): G̃ = D⁻¹ Gs D⁻¹ with D = diag(d), d = √diag(Gs), a unit diagonal.

    For binary p, with Dp = diag(p ⊙ d + 1 − p), Dp⁻¹ M(p) Dp⁻¹ = M̃(p), the masked system
    of G̃ (the set's block scaled, identity rows elsewhere), and Dp⁻¹ b = p ⊙ (b / d) for
    b = p ⊙ h, so M(p)⁻¹ b = M̃(p)⁻¹ (p ⊙ h / d) / d: the masked system of G̃ has the
    spectrum bounds of :func:`masked_spectrum` with G̃'s eigenvalues, a smaller
    condition number for the shipped systems (31, 22, 53 against 44, 74, 107 at L10,
    L15, L20), hence fewer Newton–Schulz steps.
    """
    Gs = np.asarray(Gs, dtype=np.float64)
    d = np.sqrt(np.diag(Gs))
    if not np.all(d > 0):
        raise ValueError("Gs must have a positive diagonal; check that R is positive definite")
    return Gs / np.outer(d, d), d


def masked_spectrum(Gs, binary: bool) -> tuple[float, float]:
    """Bounds [lo, hi] on the eigenvalues of M(p) = diag(p) Gs diag(p) + diag(1 − p).

    xᵀMx = (Dx)ᵀ Gs (Dx) + Σ (1 − pᵢ) xᵢ², D = diag(p), so with λ₋, λ₊ the extreme
    eigenvalues of Gs, Σ (λ₋ pᵢ² + 1 − pᵢ) xᵢ² ≤ xᵀMx ≤ Σ (λ₊ pᵢ² + 1 − pᵢ) xᵢ².
    Upper: λ₊p² + 1 − p is convex in p, so at most max(1, λ₊) on [0, 1]. Lower, for
    p ∈ [0, 1] (``subset``): λ₋p² + 1 − p is smallest at p = 1/(2λ₋) when λ₋ ≥ 1/2,
    giving 1 − 1/(4λ₋) ≥ 1/2, else at p = 1, giving λ₋ > 0 (Gs = R + β BᵀSB ≻ 0).
    For binary p (``turns``) M is Gs over the set and identity elsewhere, so by
    interlacing lo = min(1, λ₋).
    """
    ev = np.linalg.eigvalsh(np.asarray(Gs, dtype=np.float64))
    lam_min, lam_max = float(ev[0]), float(ev[-1])
    if not lam_min > 0.0:
        raise ValueError(f"Gs must be positive definite (smallest eigenvalue {lam_min:.3g}); "
                         f"check that R is positive definite")
    hi = max(1.0, lam_max)
    if binary:
        lo = min(1.0, lam_min)
    else:
        lo = 1.0 - 0.25 / lam_min if lam_min >= 0.5 else lam_min
    return lo, hi


def solve_plan(Gs, binary: bool, tol: float = 1e-7) -> tuple[float, int]:
    """(c, iterations) of :func:`newton_schulz_solve` for the masked system of ``Gs``.

    From X₀ = c I, c = 2/(lo + hi), the residual I − X_k M is (I − X₀M)^(2^k), whose
    norm is at most ρ^(2^k), ρ = (κ − 1)/(κ + 1), κ = hi/lo: the fewest k with
    ρ^(2^k) ≤ ``tol``, plus one step for float32 rounding.
    """
    lo, hi = masked_spectrum(Gs, binary)
    rho = (hi - lo) / (hi + lo)
    k = 0 if rho <= tol else math.ceil(math.log2(math.log(tol) / math.log(rho)))
    return 2.0 / (lo + hi), max(k, 1) + 1


def newton_schulz_solve(M, b, c: float, iters: int, eye=None):
    """z = M⁻¹ b for SPD M (B, N, N) by ``iters`` Newton–Schulz steps (3 ONNX nodes each).

    ONNX has no linear solve; an unrolled conjugate gradient needs N + 2 steps of
    ~15 nodes, this converges quadratically from X₀ = c I (see :func:`solve_plan`).
    """
    eye = torch.eye(M.shape[-1], dtype=M.dtype) if eye is None else eye
    # X₁ = X₀ (2I − M X₀) = 2c I − c² M
    X = (2.0 * c) * eye - (c * c) * M
    for _ in range(iters - 1):
        # X ← X (2I − M X)
        X = X @ (2.0 * eye - M @ X)
    return (X @ b.unsqueeze(-1)).squeeze(-1)


class TwinCritic(nn.Module):
    """Q1, Q2 over [features(s), a_com, symlog(a_ctrl ⊙ d_c / u_scale)].

    With ``baseline`` each Q is −scale·[c(s, u) + β x̂'ᵀ S x̂'] + NN, x̂' = A x̂ + B u,
    u = a_ctrl ⊙ d_c: the one-step cost and a quadratic value of the next prior,
    so the control part of ∂Q/∂u starts at the LQR gradient and the network
    only learns the residual (covariance, scheduling, losses).
    """

    def __init__(self, K, M, N, L, *, n_com, layernorm=True, hidden=(300, 200, 100),
                 use_aoi=False, x_scale=1.0, p_scale=1.0, u_scale=1.0, baseline=None):
        super().__init__()
        self.features = Features(K, M, N, L, x_scale, p_scale, u_scale, use_aoi)
        self.n_com = n_com
        n_in = self.features.dim + n_com + N
        self.q1 = mlp(n_in, hidden, 1, layernorm)
        self.q2 = mlp(n_in, hidden, 1, layernorm)
        self.register_buffer("u_scale", torch.tensor(float(u_scale)))
        self.has_baseline = baseline is not None
        if baseline is not None:
            for k in ("A", "B", "Q", "R", "S"):
                self.register_buffer(k, torch.as_tensor(baseline[k], dtype=torch.float32))
            self.beta = float(baseline["beta"])
            self.scale = float(baseline["scale"])

    def forward(self, state, a_com, u):
        """state: dict of raw float32 tensors; a_com (B, *com); u = a_ctrl ⊙ d_c (B, N)."""
        x_hat = state["x_hat"]
        B = x_hat.shape[0]
        f = self.features(x_hat, state["P"], state["u_prev"], state["csi"], state.get("aoi"))
        parts = [f, a_com.reshape(B, -1)] if self.n_com else [f]
        z = torch.cat(parts + [symlog(u / self.u_scale)], dim=1)
        q1, q2 = self.q1(z)[:, 0], self.q2(z)[:, 0]
        if self.has_baseline:
            b = self.baseline(state, u)
            q1, q2 = q1 + b, q2 + b
        return q1, q2

    def baseline(self, state, u):
        x = torch.clamp(state["x_hat"], -X_CLAMP, X_CLAMP)
        u = torch.clamp(u, -X_CLAMP, X_CLAMP)
        P = torch.clamp(state["P"], -X_CLAMP, X_CLAMP)
        c = ((x @ self.Q) * x).sum(1) + torch.einsum("ij,bji->b", self.Q, P)
        c = c + ((u @ self.R) * u).sum(1)
        xn = x @ self.A.T + u @ self.B.T
        return -self.scale * (c + self.beta * ((xn @ self.S) * xn).sum(1))
