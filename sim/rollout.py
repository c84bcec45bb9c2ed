"""Policy improvement by rollout (Bertsekas) over a base heuristic: an offline expert.

Each slot, for each plant, a neighbourhood of candidate matchings around the base
policy's own is scored by simulating the plant forward: the candidate in the decision
slot, then ``horizon`` slots of the base policy, then a terminal value
β^{H+1}(x̂ᵀSx̂ + Tr(SP)). The futures are sampled from the controller's belief
(x ~ N(x̂, P)) and the true channel chains, with the same draws for every candidate of
a plant (common random numbers), so candidates are compared by paired differences. A
candidate replaces the base matching only when its mean cost difference plus ``k_se``
standard errors is below zero; otherwise the base matching is kept. Commands are the
base controller's (sa_lqr over the candidate's actuator set).

``act(obs, anchor=D)`` builds the candidates around another matching D instead (a learned
actor's own, for its distillation): D is then the candidate the others are scored against
and kept when none clears the bar; the simulated slots after the decision stay the base's.

It uses the scenario's true transition matrices, which a deployed controller does not
know, and it does not fit in a slot: it is a reference row and a teacher, not a
controller for the service. Everything is batched over plants × candidates × futures in
numpy; the matching inside the simulation is an exact max-weight matching by dynamic
programming over channel subsets (numba, L ≤ ``DP_MAX_L``), else scipy's.

The futures are drawn from each plant's policy stream (``reset(rngs)``), so a run is a
function of the seed; the base policy never draws from it.
"""

from __future__ import annotations

import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from wncs import estimator, plant
from wncs.cost import aoi_next
from wncs.lqr import modified_lqr
from wncs.matching import DROP_BELOW
from wncs.policies import AlternatingAoI, SuccessAwareAoI, ValueOfInformation, make_policy
from wncs.scenario import Scenario

from .env import _cov_sqrt

BASES = ("voi+sa_lqr", "sa_aoi+sa_lqr", "alt_aoi+sa_lqr")
NEIGHBOURHOODS = ("base", "toggle", "pairs")

try:  # numba is a dependency of wncs.kernels; fall back to scipy when it is absent
    from numba import njit
except ImportError:  # pragma: no cover
    njit = None


def _hungarian(W, drop, out, a, u, v, p, way, minv, used):
    """Max-weight matching of one (D, L) weight matrix (L ≤ D) by the Hungarian method
    (shortest augmenting paths with potentials, O(L²·D)); pairs of weight ≤ drop count 0
    and are left out of ``out`` (the channel of each device, −1 for none)."""
    Dd, L = W.shape
    for i in range(L):
        for j in range(Dd):
            w = W[j, i]
            a[i + 1, j + 1] = -w if w > drop else 0.0
    for j in range(Dd + 1):
        v[j] = 0.0
        p[j] = 0
        way[j] = 0
    for i in range(L + 1):
        u[i] = 0.0
    for i in range(1, L + 1):
        p[0] = i
        j0 = 0
        for j in range(Dd + 1):
            minv[j] = np.inf
            used[j] = False
        while True:
            used[j0] = True
            i0 = p[j0]
            delta = np.inf
            j1 = 0
            for j in range(1, Dd + 1):
                if not used[j]:
                    cur = a[i0, j] - u[i0] - v[j]
                    if cur < minv[j]:
                        minv[j] = cur
                        way[j] = j0
                    if minv[j] < delta:
                        delta = minv[j]
                        j1 = j
            for j in range(Dd + 1):
                if used[j]:
                    u[p[j]] += delta
                    v[j] -= delta
                else:
                    minv[j] -= delta
            j0 = j1
            if p[j0] == 0:
                break
        while True:
            j1 = way[j0]
            p[j0] = p[j1]
            j0 = j1
            if j0 == 0:
                break
    for j in range(Dd):
        out[j] = -1
        i = p[j + 1] - 1
        if i >= 0 and W[j, i] > drop:
            out[j] = i


def _hungarian_work(Dd, L):
    """The workspace of :func:`_hungarian` for (Dd, L) weights, allocated once a caller."""
    return (np.zeros((L + 1, Dd + 1)), np.zeros(L + 1), np.zeros(Dd + 1),
            np.zeros(Dd + 1, np.int64), np.zeros(Dd + 1, np.int64), np.zeros(Dd + 1),
            np.zeros(Dd + 1, np.bool_))


def _match_all(W, drop, out):
    n, Dd, L = W.shape
    a, u, v, p, way, minv, used = _hungarian_work(Dd, L)
    for k in range(n):
        _hungarian(W[k], drop, out[k], a, u, v, p, way, minv, used)


if njit is not None:
    _hungarian = njit(cache=True)(_hungarian)
    _hungarian_work = njit(cache=True)(_hungarian_work)
    _match_all = njit(cache=True)(_match_all)


def match_channels(W, drop: float = DROP_BELOW):
    """Maximum-weight matching of each (M+N)×L weight matrix of W (n, M+N, L), pairs of
    weight ≤ ``drop`` never used: the channel of every device (n, M+N), −1 for none.

    The same total weight as ``linear_sum_assignment`` with the light pairs dropped (ties
    may pick another matching of equal weight)."""
    W = np.ascontiguousarray(W, dtype=np.float64)
    if W.shape[2] > W.shape[1]:
        raise ValueError("match_channels needs L ≤ M+N")
    out = np.empty(W.shape[:2], dtype=np.int64)
    _match_all(W, float(drop), out)
    return out


def _solve_masked(G, rhs, mask, N, M_, z):
    """z = solve of the masked system (identity rows where mask is 0), Gaussian
    elimination with partial pivoting; M_ (N, N+1) is work space."""
    for i in range(N):
        for j in range(N):
            if mask[i] and mask[j]:
                M_[i, j] = G[i, j]
            elif i == j:
                M_[i, j] = 1.0
            else:
                M_[i, j] = 0.0
        M_[i, N] = rhs[i] if mask[i] else 0.0
    for c in range(N):
        piv = c
        best = abs(M_[c, c])
        for r in range(c + 1, N):
            if abs(M_[r, c]) > best:
                best = abs(M_[r, c])
                piv = r
        if piv != c:
            for j in range(N + 1):
                t = M_[c, j]
                M_[c, j] = M_[piv, j]
                M_[piv, j] = t
        for r in range(c + 1, N):
            f = M_[r, c] / M_[c, c]
            if f != 0.0:
                for j in range(c, N + 1):
                    M_[r, j] -= f * M_[c, j]
    for r in range(N - 1, -1, -1):
        acc = M_[r, N]
        for j in range(r + 1, N):
            acc -= M_[r, j] * z[j]
        z[r] = acc / M_[r, r]


def _p_ct(P, C, m, Pc):
    """Pc = P c_mᵀ (c_m the m-th row of C), into Pc."""
    K = P.shape[0]
    for i in range(K):
        a_ = 0.0
        for j in range(K):
            a_ += P[i, j] * C[m, j]
        Pc[i] = a_


def _simulate(mode, steps, terminal, plant_of, fut_of, ch_first, x0, xh0, P0, aoi0, h0,
              w_d, v_d, pk_d, chn_d, A, Bm, C, Vd, Wn, Q, Rc, beta, x_max, succ, cum_lo,
              cum_mid, Gg, Hg, Sv, SA, bSb, Sterm, drop, total):
    """Cost of every element (candidate × future) over ``steps`` slots: the element's
    first channels, then the base scheduler's matching (mode 0 voi, 1 sa_aoi, 2 alt_aoi)
    with the subset gain; the covariance mKF by sequential scalar updates (V diagonal),
    the clipped true plant, birth–death channel steps; discounted, plus the terminal
    value when ``terminal``."""
    n = total.shape[0]
    K = A.shape[0]
    N = Bm.shape[1]
    M = C.shape[0]
    Dd = M + N
    L = h0.shape[2]
    x = np.empty(K)
    xh = np.empty(K)
    P = np.empty((K, K))
    T1 = np.empty((K, K))
    aoi = np.empty(Dd, np.int64)
    h = np.empty((Dd, L), np.int64)
    ch = np.empty(Dd, np.int64)
    W = np.empty((Dd, L))
    wdev = np.empty(Dd)
    dlv = np.empty(Dd, np.bool_)
    mask = np.empty(N, np.bool_)
    rhs = np.empty(N)
    z = np.empty(N)
    urx = np.empty(N)
    Mw = np.empty((N, N + 1))
    Pc = np.empty(K)
    tmp = np.empty(K)
    ha, hu, hv, hp, hw, hm, hus = _hungarian_work(Dd, L)
    Hn = succ.shape[0]
    for e in range(n):
        b = plant_of[e]
        f = fut_of[e]
        for i in range(K):
            x[i] = x0[f, i]
            xh[i] = xh0[b, i]
            for j in range(K):
                P[i, j] = P0[b, i, j]
        for d in range(Dd):
            aoi[d] = aoi0[b, d]
            for lch in range(L):
                h[d, lch] = h0[b, d, lch]
        acc = 0.0
        disc = 1.0
        for s in range(steps):
            if s == 0:
                for d in range(Dd):
                    ch[d] = ch_first[e, d]
            else:
                if mode == 0:
                    for m in range(M):
                        # v_m = c P S P cᵀ / (c P cᵀ + V_mm)
                        _p_ct(P, C, m, Pc)
                        den = Vd[m]
                        for i in range(K):
                            den += C[m, i] * Pc[i]
                        num = 0.0
                        for i in range(K):
                            a_ = 0.0
                            for j in range(K):
                                a_ += Sv[i, j] * Pc[j]
                            num += Pc[i] * a_
                        wdev[m] = num / den + 1e-3
                    for k in range(N):
                        a_ = 0.0
                        for i in range(K):
                            bs = 0.0
                            for j in range(K):
                                bs += Bm[j, k] * SA[j, i]
                            a_ += bs * xh[i]
                        wdev[M + k] = a_ * a_ / (Rc[k, k] + bSb[k]) + 1e-3
                elif mode == 1:
                    for d in range(Dd):
                        wdev[d] = aoi[d] + 1.0
                else:
                    for d in range(Dd):
                        if d < M:
                            wdev[d] = aoi[d] + 1.0
                        elif aoi[d] > 0:
                            wdev[d] = 1e3 + aoi[d]
                        else:
                            wdev[d] = 0.0
                for d in range(Dd):
                    for lch in range(L):
                        W[d, lch] = wdev[d] * succ[h[d, lch]]
                _hungarian(W, drop, ch, ha, hu, hv, hp, hw, hm, hus)
            for d in range(Dd):
                pr = succ[h[d, ch[d]]] if ch[d] >= 0 else 0.0
                dlv[d] = pk_d[f, s, d] < pr
            for k in range(N):
                mask[k] = ch[M + k] >= 0
                a_ = 0.0
                for i in range(K):
                    a_ += Hg[k, i] * xh[i]
                rhs[k] = a_
            _solve_masked(Gg, rhs, mask, N, Mw, z)
            for k in range(N):
                urx[k] = -z[k] if (mask[k] and dlv[M + k]) else 0.0
            c = 0.0
            for i in range(K):
                for j in range(K):
                    c += xh[i] * Q[i, j] * xh[j] + Q[i, j] * P[j, i]
            for i in range(N):
                for j in range(N):
                    c += urx[i] * Rc[i, j] * urx[j]
            acc += disc * c
            disc *= beta
            # measurement update on the received rows, one scalar row at a time
            for m in range(M):
                if not dlv[m]:
                    continue
                y = v_d[f, s, m]
                for i in range(K):
                    y += C[m, i] * x[i]
                _p_ct(P, C, m, Pc)
                sm = Vd[m]
                inn = y
                for i in range(K):
                    sm += C[m, i] * Pc[i]
                    inn -= C[m, i] * xh[i]
                for i in range(K):
                    xh[i] += Pc[i] / sm * inn
                for i in range(K):
                    for j in range(K):
                        P[i, j] -= Pc[i] * Pc[j] / sm
            # predict: x̂ = A x̂ + B u_rx, P = A P Aᵀ + W; the true plant moves
            for i in range(K):
                a_ = 0.0
                bx = 0.0
                for j in range(K):
                    a_ += A[i, j] * xh[j]
                    bx += A[i, j] * x[j]
                for k in range(N):
                    a_ += Bm[i, k] * urx[k]
                    bx += Bm[i, k] * urx[k]
                tmp[i] = a_
                bx += w_d[f, s, i]
                Pc[i] = min(max(bx, -x_max), x_max)
            for i in range(K):
                xh[i] = tmp[i]
                x[i] = Pc[i]
            for i in range(K):
                for j in range(K):
                    a_ = 0.0
                    for k in range(K):
                        a_ += A[i, k] * P[k, j]
                    T1[i, j] = a_
            for i in range(K):
                for j in range(i, K):
                    a_ = Wn[i, j]
                    for k in range(K):
                        a_ += T1[i, k] * A[j, k]
                    P[i, j] = a_
                    P[j, i] = a_
            for d in range(Dd):
                aoi[d] = 0 if dlv[d] else aoi[d] + 1
                for lch in range(L):
                    hh = h[d, lch]
                    uu = chn_d[f, s, d, lch]
                    nx = (hh - 1 + (1 if uu >= cum_lo[d, lch, hh] else 0)) if hh > 0 else 0
                    nx += 1 if uu >= cum_mid[d, lch, hh] else 0
                    h[d, lch] = min(nx, Hn - 1)
        if terminal:
            c = 0.0
            for i in range(K):
                for j in range(K):
                    c += xh[i] * Sterm[i, j] * xh[j] + Sterm[i, j] * P[j, i]
            acc += disc * c
        total[e] = acc


if njit is not None:
    _solve_masked = njit(cache=True)(_solve_masked)
    _p_ct = njit(cache=True)(_p_ct)
    _simulate = njit(cache=True)(_simulate)


class RolloutPolicy:
    """Rollout over a base heuristic (``voi+sa_lqr``, ``sa_aoi+sa_lqr``, ``alt_aoi+sa_lqr``).

    Parameters
    ----------
    horizon : int
        H, the slots of the base policy simulated after the decision slot.
    futures : int
        R, the sampled futures per plant, common to all its candidates.
    neighbourhood : str
        ``base`` (the base matching alone: the base policy itself), ``toggle`` (the base
        matching and, for every device, the best matching with that device forced in,
        if the base leaves it out, or out, if the base schedules it) or ``pairs`` (toggle
        and every pair of devices toggled together).
    k_se : float
        A candidate is chosen only if its mean cost difference to the base + k_se standard
        errors is below 0 (the lowest such score wins).
    episode_slots : int or None
        Slots of an episode: the lookahead stops at its end (no terminal value past it).
    engine : str
        ``numba`` (one compiled loop per candidate × future; needs a diagonal V) or
        ``numpy`` (batched arrays, the reference).
    """

    no_contention = False
    randomised = False

    def __init__(self, scenario: Scenario, loss_rates: dict, base: str = "voi+sa_lqr",
                 horizon: int = 10, futures: int = 32, neighbourhood: str = "pairs",
                 k_se: float = 1.0, episode_slots: int | None = 100, engine: str = "numba"):
        if base not in BASES:
            raise ValueError(f"base must be one of {BASES}, not {base!r}")
        if neighbourhood not in NEIGHBOURHOODS:
            raise ValueError(f"neighbourhood must be one of {NEIGHBOURHOODS}")
        sc = scenario
        self.sc = sc
        self.base = make_policy(base, sc, loss_rates)
        self.name = f"rollout({base})"
        self.gain = self.base.controller.gain
        E = np.asarray(self.base.info["loss_rates"])
        self.S = modified_lqr(sc.A, sc.B, sc.Q, sc.R, sc.beta, E).S
        self.H, self.R, self.k_se = int(horizon), int(futures), float(k_se)
        self.neighbourhood = neighbourhood
        self.episode_slots = episode_slots
        diag_v = np.count_nonzero(sc.V - np.diag(np.diag(sc.V))) == 0
        if engine not in ("numba", "numpy"):
            raise ValueError("engine must be numba or numpy")
        self.engine = engine if (engine == "numpy" or (njit is not None and diag_v)) else "numpy"
        sch = self.base.scheduler
        self._mode = (0 if isinstance(sch, ValueOfInformation)
                      else 2 if isinstance(sch, AlternatingAoI) else 1)
        K, N = sc.K, sc.N
        self._voi = ((sch.S, sch.SA, sch.bSb) if self._mode == 0
                     else (np.zeros((K, K)), np.zeros((K, K)), np.zeros(N)))
        self.Lw, self.Lv = _cov_sqrt(sc.W), _cov_sqrt(sc.V)
        self._succ = sc.success
        T = np.asarray(sc.transitions)
        Hn = T.shape[-1]
        far = np.abs(np.arange(Hn)[:, None] - np.arange(Hn)[None]) > 1
        if np.any(T[..., far] > 0):
            raise ValueError("the rollout's channel step needs birth-death chains")
        cum = sc.cum_transitions  # (D, L, H, H)
        hh = np.arange(Hn)
        self._cum_lo = cum[:, :, hh, np.maximum(hh - 1, 0)]  # Pr(next < h)
        self._cum_mid = cum[:, :, hh, hh]  # Pr(next ≤ h)
        self._gain_index = {float(g): i for i, g in enumerate(sc.gains)}
        self.stats = {"decisions": 0, "changed": 0, "seconds": 0.0, "plant_slots": 0}

    # ------------------------------------------------------------------ policy interface
    def reset(self, rngs):
        self.rngs = list(rngs)
        self.base.reset(self.rngs)

    def observe(self, D, delivered):
        self.base.observe(D, delivered)

    def device_weights(self, obs):
        """The base scheduler's per-device weight (B, M+N); its matching weight is this
        times the success probability."""
        s = self.base.scheduler
        if isinstance(s, ValueOfInformation):
            return s.values(obs) + 1e-3
        if isinstance(s, AlternatingAoI):
            return s.device_weights(obs.aoi)
        if isinstance(s, SuccessAwareAoI):
            return np.asarray(obs.aoi, dtype=np.float64) + 1.0
        raise TypeError(type(s))

    def _h_of(self, csi):
        """Channel state indices of linear gains (exactly the scenario's levels)."""
        g = np.asarray(csi, dtype=np.float64)
        h = np.searchsorted(self.sc.gains, g)
        return np.clip(h, 0, len(self.sc.gains) - 1)

    def base_weights(self, obs):
        """The base scheduler's matching weights (B, M+N, L): its device weight times the
        success probability of each (device, channel) pair."""
        return self.device_weights(obs)[:, :, None] * self._succ[self._h_of(obs.csi)]

    def default_anchor_weights(self, obs, anchor):
        """Default matching weights around an ``anchor`` matching (B, M+N, L) bool given
        without its own: the base's weights scaled below 1, plus 1 on the anchor's pairs."""
        W = self.base_weights(obs)
        return W / (W.max(axis=(1, 2), keepdims=True) + 1.0) + np.asarray(anchor, float)

    def candidates(self, obs, D0, weights=None):
        """Candidate channel vectors per plant: list of (C_b, M+N) int arrays, the matching
        D0 first, duplicates removed. The toggles are best matchings of ``weights`` (B, M+N,
        L) with one device (or two) forced in or out; by default the base's weights
        (:meth:`base_weights`), whose matching D0 is."""
        sc = self.sc
        B = D0.shape[0]
        ch0 = np.where(D0.any(axis=2), D0.argmax(axis=2), -1)
        if self.neighbourhood == "base":
            return [ch0[b: b + 1] for b in range(B)]
        succ = self._succ[self._h_of(obs.csi)]  # (B, D, L)
        W = (self.base_weights(obs) if weights is None
             else np.asarray(weights, dtype=np.float64))
        big = 1e6 * (W.max(axis=(1, 2)) + 1.0)  # (B,)
        usable = succ >= 0.5
        sched = ch0 >= 0
        Dd = sc.D
        toggles = [(d,) for d in range(Dd)]
        if self.neighbourhood == "pairs":
            toggles += [(a, b) for a in range(Dd) for b in range(a + 1, Dd)]
        Wc = np.repeat(W[:, None], len(toggles), axis=1)  # (B, C, D, L)
        for c, devs in enumerate(toggles):
            for d in devs:
                force_in = ~sched[:, d]
                Wc[:, c, d] = np.where(force_in[:, None],
                                       W[:, d] + big[:, None] * usable[:, d], 0.0)
        chs = match_channels(Wc.reshape(B * len(toggles), Dd, sc.L)).reshape(
            B, len(toggles), Dd)
        out = []
        for b in range(B):
            allc = np.concatenate([ch0[b: b + 1], chs[b]])
            _, first = np.unique(allc, axis=0, return_index=True)
            out.append(allc[np.sort(first)])  # index 0 (the base) is always first
        return out

    def act(self, obs, anchor=None, anchor_weights=None):
        """The decision of every plant. With ``anchor`` (B, M+N, L) bool, the candidates
        are built around that matching instead of the base's: it is candidate 0 (what the
        others are scored against and what is kept when none clears the bar), the toggles
        are best matchings of ``anchor_weights`` (B, M+N, L; the weights whose matching the
        anchor is, e.g. a learned actor's κ ⊙ a_com; default :meth:`default_anchor_weights`) with
        a device forced in or out. The simulated slots after the decision are the base's
        either way."""
        t0 = time.process_time()
        D0, u0 = self.base.act(obs)
        self.last_base = D0  # the base's own matching of this slot (for a cloning target)
        W = None
        if anchor is not None:
            D0 = np.asarray(anchor, dtype=bool)
            W = (self.default_anchor_weights(obs, D0) if anchor_weights is None
                 else np.asarray(anchor_weights, dtype=np.float64))
            u0 = self._commands(obs, D0)
        self.last_anchor = D0  # candidate 0: the base's matching, or the anchor
        cands = self.candidates(obs, D0, W)
        B = D0.shape[0]
        t = int(obs.t[0])
        H = self.H
        terminal = True
        if self.episode_slots is not None:
            H = max(0, min(H, self.episode_slots - 1 - t))
            terminal = t + 1 + H < self.episode_slots
        n_c = np.array([len(c) for c in cands])
        todo = np.flatnonzero(n_c > 1)
        D, u = D0.copy(), u0.copy()
        # the chosen candidate's estimated gain over the base (mean cost difference to it,
        # negated) and its standard error over the futures; 0 where the base is kept
        self.last_gain, self.last_gain_se = np.zeros(B), np.zeros(B)
        # per plant: every candidate's channel vector (C, M+N) (-1: not scheduled; the base,
        # or the anchor, first) and its mean cost difference to candidate 0 over the futures
        # and that difference's standard error (C,) (0 for candidate 0); recorded, not used
        # to decide
        self.last_candidates = [(cands[b], np.zeros(len(cands[b])), np.zeros(len(cands[b])))
                                for b in range(B)]
        if todo.size:
            chosen, gains, diffs = self._choose(obs, [cands[b] for b in todo], todo, H,
                                                terminal)
            for b, (mean, se) in zip(todo, diffs, strict=True):
                self.last_candidates[b] = (cands[b], np.concatenate([[0.0], mean]),
                                           np.concatenate([[0.0], se]))
            for b, ch, g in zip(todo, chosen, gains, strict=True):
                if ch is None:
                    continue
                self.last_gain[b], self.last_gain_se[b] = g
                Db = np.zeros((self.sc.D, self.sc.L), dtype=bool)
                idx = np.flatnonzero(ch >= 0)
                Db[idx, ch[idx]] = True
                D[b] = Db
                self.stats["changed"] += 1
            u = self._commands(obs, D)
        self.stats["decisions"] += B
        self.stats["plant_slots"] += B
        self.stats["seconds"] += time.process_time() - t0
        return D, u

    def _commands(self, obs, D):
        """The base controller's commands (B, N) for the matchings D: sa_lqr over each
        plant's scheduled actuators, 0 on the others."""
        mask = D[:, self.sc.M:].any(axis=2)
        return np.where(mask, self.gain(obs.x_hat, mask), 0.0)

    # ------------------------------------------------------------------ the simulation
    def _choose(self, obs, cands, plants, H, terminal):
        """Simulate every candidate of each plant over its R common futures; the chosen
        channel vector per plant (None: keep the base), its (gain, se) over the base, and
        every non-base candidate's (mean, se) of its cost difference to the base."""
        sc = self.sc
        R, K, M, Dd, L = self.R, sc.K, sc.M, sc.D, sc.L
        n_c = np.array([len(c) for c in cands])
        owner = np.repeat(np.arange(len(plants)), n_c)  # entry → index into plants
        ch_first = np.concatenate(cands)  # (J, D)
        # futures per plant (common to its candidates), from each plant's policy stream
        draws = []
        for b in plants:
            rng = self.rngs[b]
            draws.append({
                "z0": rng.standard_normal((R, K)),
                "w": rng.standard_normal((H + 1, R, K)) @ self.Lw.T,
                "v": rng.standard_normal((H + 1, R, M)) @ self.Lv.T,
                "pk": rng.random((H + 1, R, Dd)),
                "chn": rng.random((H + 1, R, Dd, L)),
            })
        dr = {k: np.stack([d[k] for d in draws]) for k in draws[0]}  # leading plant axis
        if self.engine == "numba":
            total = self._simulate_numba(obs, plants, owner, ch_first, dr, H, terminal)
        else:
            total = self._simulate_numpy(obs, plants, owner, ch_first, dr, H, terminal)
        total = total.reshape(len(owner), R)
        chosen, gains = [], []
        diffs = []
        start = 0
        for i, n in enumerate(n_c):
            tot = total[start: start + n]
            diff = tot[1:] - tot[0]
            mean = diff.mean(axis=1)
            se = diff.std(axis=1, ddof=1) / np.sqrt(R) if R > 1 else np.zeros_like(mean)
            with np.errstate(invalid="ignore"):  # k_se = inf on se = 0
                score = np.nan_to_num(mean + self.k_se * se, nan=np.inf)
            diffs.append((mean, se))
            k = int(np.argmin(score))
            chosen.append(cands[i][k + 1] if score[k] < 0 else None)
            gains.append((-float(mean[k]), float(se[k])))
            start += n
        return chosen, gains, diffs

    def _simulate_numpy(self, obs, plants, owner, ch_first, dr, H, terminal):
        sc = self.sc
        R, M, Dd, L = self.R, sc.M, sc.D, sc.L
        J = len(owner)
        pl = plants[owner]

        def per_entry(a):  # (P, …, R, …) indexed by owner → (J·R, …)
            return a[owner].reshape((J * R,) + a.shape[2:])

        x_hat = np.repeat(obs.x_hat[pl], R, axis=0)
        P = np.repeat(obs.P[pl], R, axis=0)
        x = per_entry(self._x0(obs, plants, dr["z0"]))
        aoi = np.repeat(np.asarray(obs.aoi)[pl], R, axis=0)
        h = np.repeat(self._h_of(obs.csi)[pl], R, axis=0)
        ch = np.repeat(ch_first, R, axis=0)
        total = np.zeros(J * R)
        disc = 1.0
        rows = np.arange(J * R)[:, None]
        dl = (np.arange(Dd)[:, None], np.arange(L)[None, :])
        for s in range(H + 1):
            if s > 0:
                ob = SimpleNamespace(x_hat=x_hat, P=P, aoi=aoi)
                W = self.device_weights(ob)[:, :, None] * self._succ[h]
                ch = match_channels(W)
            has = ch >= 0
            p = np.where(has, self._succ[h[rows, np.arange(Dd)[None], np.maximum(ch, 0)]], 0.0)
            delivered = per_entry(dr["pk"][:, s]) < p
            mask = has[:, M:]
            u = np.where(mask, self.gain(x_hat, mask), 0.0)
            u_rx = np.where(delivered[:, M:], u, 0.0)
            c = (np.einsum("bi,ij,bj->b", x_hat, sc.Q, x_hat)
                 + np.einsum("ij,bji->b", sc.Q, P)
                 + np.einsum("bi,ij,bj->b", u_rx, sc.R, u_rx))
            total += disc * c
            disc *= sc.beta
            y = plant.measure(x, per_entry(dr["v"][:, s]), sc.C)
            x_hat, P = estimator.step(x_hat, P, y, delivered[:, :M], u_rx,
                                      sc.A, sc.B, sc.C, sc.V, sc.W)
            x = plant.step(x, u_rx, per_entry(dr["w"][:, s]), sc.A, sc.B, sc.x_max)
            aoi = aoi_next(aoi, delivered)
            h = self._next_h(h, per_entry(dr["chn"][:, s]), dl)
        if terminal:
            total += disc * (np.einsum("bi,ij,bj->b", x_hat, self.S, x_hat)
                             + np.einsum("ij,bji->b", self.S, P))
        return total

    def _x0(self, obs, plants, z0):
        """Sampled true states x ~ N(x̂, P) of each plant's futures: (P, R, K)."""
        P0 = obs.P[plants]
        ev, U = np.linalg.eigh(0.5 * (P0 + np.swapaxes(P0, 1, 2)))
        Ls = U * np.sqrt(np.clip(ev, 0.0, None))[:, None, :]
        return obs.x_hat[plants][:, None, :] + np.einsum("pkl,prl->prk", Ls, z0)

    def _simulate_numba(self, obs, plants, owner, ch_first, dr, H, terminal):
        sc = self.sc
        R = self.R
        J = len(owner)
        Pn = len(plants)
        plant_of = np.repeat(owner, R)
        fut_of = (owner[:, None] * R + np.arange(R)[None]).ravel()

        def fut(a):  # (P, H+1, R, …) → (P·R, H+1, …)
            return np.ascontiguousarray(np.swapaxes(a, 1, 2).reshape((Pn * R,) + a.shape[1:2]
                                                                     + a.shape[3:]))

        x0 = np.ascontiguousarray(self._x0(obs, plants, dr["z0"]).reshape(Pn * R, sc.K))
        c64 = np.ascontiguousarray
        total = np.empty(J * R)
        Sv, SA, bSb = self._voi
        _simulate(self._mode, H + 1, bool(terminal), plant_of, fut_of,
                  c64(np.repeat(ch_first, R, axis=0)), x0, c64(obs.x_hat[plants]),
                  c64(obs.P[plants]), c64(np.asarray(obs.aoi, dtype=np.int64)[plants]),
                  c64(self._h_of(obs.csi)[plants]), fut(dr["w"]), fut(dr["v"]),
                  fut(dr["pk"]), fut(dr["chn"]), c64(sc.A), c64(sc.B), c64(sc.C),
                  c64(np.diag(sc.V)), c64(sc.W), c64(sc.Q), c64(sc.R), float(sc.beta),
                  float(sc.x_max), c64(self._succ), c64(self._cum_lo), c64(self._cum_mid),
                  c64(self.gain.G), c64(self.gain.H), c64(Sv), c64(SA), c64(bSb),
                  c64(self.S), float(DROP_BELOW), total)
        return total

    def _next_h(self, h, uu, dl):
        """The birth–death step of every chain: the inverse-CDF draw of
        :func:`wncs.channel.sample_states` reading only the two cumulative entries a
        birth–death row can fall in (below h − 1 it is 0, from h + 1 on 1)."""
        lo = self._cum_lo[dl[0][None], dl[1][None], h]
        mid = self._cum_mid[dl[0][None], dl[1][None], h]
        nxt = np.where(h > 0, h - 1 + (uu >= lo), 0) + (uu >= mid)
        return np.minimum(nxt, len(self.sc.gains) - 1)

    def decision_ms(self) -> float:
        """CPU milliseconds per plant-slot so far."""
        return 1e3 * self.stats["seconds"] / max(self.stats["plant_slots"], 1)


# ---------------------------------------------------------------------------- command line


def evaluate_rollout(scenario: Scenario, loss_rates: dict, *, base: str, episodes: int,
                     seed: int = 0, chunk: int = 20, progress=None, done=None, **kw) -> dict:
    """The rollout policy and its base on the same EVAL episodes, ``chunk`` at a time.

    ``done`` holds the per-episode results of chunks already run (a resumed run), and
    ``progress(result)`` is called after every chunk with the results so far."""
    from .evaluate import paired, rollout, summarise

    res = done or {"base": {}, "rollout": {}, "cpu_s": 0.0, "plant_slots": 0, "changed": 0}
    base_pol = make_policy(base, scenario, loss_rates)
    for start in range(0, episodes, chunk):
        key = str(start)
        if key in res["rollout"]:
            continue
        n = min(chunk, episodes - start)
        ro = RolloutPolicy(scenario, loss_rates, base=base, **kw)
        for name, pol in (("base", base_pol), ("rollout", ro)):
            out = rollout(scenario, pol, n, seed, episode0=start, batch=n)
            res[name][key] = {k: out[k].tolist() for k in
                              ("cost", "state", "estimation", "control", "true_cost")}
        res["cpu_s"] += ro.stats["seconds"]
        res["plant_slots"] += ro.stats["plant_slots"]
        res["changed"] += ro.stats["changed"]
        if progress is not None:
            progress(res)
    keys = sorted(res["rollout"], key=int)
    cat = {name: {k: np.concatenate([np.asarray(res[name][c][k]) for c in keys])
                  for k in ("cost", "state", "estimation", "control", "true_cost")}
           for name in ("base", "rollout")}
    sb, sr = summarise(cat["base"]), summarise(cat["rollout"])
    return {"base": sb, "rollout": sr, "paired": paired(sr, sb),
            "decision_ms": 1e3 * res["cpu_s"] / max(res["plant_slots"], 1),
            "changed_share": res["changed"] / max(res["plant_slots"], 1),
            "episodes": len(sb["episode_J"]), "raw": res}


def write_summary(path, r: dict, cfg: dict, command: str, commit: str) -> None:
    """The summary JSON and its Markdown (.md beside it)."""
    import json

    doc = {"config": cfg, "command": command, "commit": commit, **r}
    path.write_text(json.dumps(doc, indent=1) + "\n")
    b, ro, p = r["base"], r["rollout"], r["paired"]
    md = [f"# Rollout over {cfg['base']} at {Path(cfg['scenario']).stem}", "",
          f"`{command}` (commit {commit}; EVAL episodes 0–{r['episodes'] - 1}, seed "
          f"{cfg['seed']}; J per slot, SPEC §2).", "",
          "| policy | J ± se | state / est. / control | paired vs base | ratio | decision |",
          "|---|---:|---|---:|---:|---:|"]
    for name, row in ((cfg["base"], b), (f"rollout({cfg['base']})", ro)):
        pa = row["parts"]
        is_ro = row is ro
        md.append(f"| {name} | {row['J']:.2f} ± {row['J_se']:.2f} | {pa['state']:.1f} / "
                  f"{pa['estimation']:.1f} / {pa['control']:.1f} | "
                  + (f"{p['diff']:+.2f} ± {p['diff_se']:.2f} | {p['ratio']:.3f} | "
                     f"{r['decision_ms']:.1f} ms CPU a plant-slot |" if is_ro
                     else "— | 1 | a matching |"))
    d = np.asarray(ro["episode_J"]) - np.asarray(b["episode_J"])
    order = np.argsort(d)
    md += ["", f"Candidates: `{cfg['neighbourhood']}`, H = {cfg['horizon']} base slots after "
           f"the decision, R = {cfg['futures']} common futures, a candidate taken when its mean "
           f"difference + {cfg['k_se']:g} se < 0; it changed the base's matching in "
           f"{100 * r['changed_share']:.0f} % of plant-slots. Median per-episode difference "
           f"{np.median(d):+.2f}; without the three episodes it gains most on, "
           f"{d[order[3:]].mean():+.2f} ± {d[order[3:]].std(ddof=1) / np.sqrt(d.size - 3):.2f}"
           f" (the three: {', '.join(f'{x:+.1f}' for x in d[order[:3]])}). Decision time "
           "is CPU time of one thread, plants decided side by side."]
    path.with_suffix(".md").write_text("\n".join(md) + "\n")


def main(argv=None) -> int:
    import argparse
    import json
    import os
    import subprocess
    import sys

    from wncs.scenario import load

    from .evaluate import loss_rates_for

    ap = argparse.ArgumentParser(
        prog="python -m sim.rollout",
        description="Rollout over a base heuristic, paired with the base on EVAL episodes.")
    ap.add_argument("--scenario", default="scenarios/L5-N5-M5.json")
    ap.add_argument("--base", default="voi+sa_lqr", choices=BASES)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--horizon", type=int, default=10, help="base slots after the decision")
    ap.add_argument("--futures", type=int, default=32, help="common futures per plant")
    ap.add_argument("--neighbourhood", default="pairs", choices=NEIGHBOURHOODS)
    ap.add_argument("--k-se", type=float, default=1.0, help="standard errors a candidate "
                    "must beat the base by")
    ap.add_argument("--chunk", type=int, default=20, help="episodes run side by side")
    ap.add_argument("--out", required=True, help="JSON result with every slot's costs "
                    "(resumed when it exists)")
    ap.add_argument("--summary", help="also write the summary (J, se, paired difference, "
                    "per-episode J) to this .json and its Markdown beside it (.md)")
    a = ap.parse_args(argv)
    sc = load(a.scenario)
    lr, _ = loss_rates_for(sc)
    out = Path(a.out)
    cfg = {k: getattr(a, k) for k in ("scenario", "base", "episodes", "seed", "horizon",
                                      "futures", "neighbourhood", "k_se", "chunk")}
    done = None
    if out.exists():
        old = json.loads(out.read_text())
        def same(c):  # more episodes extend a run: its chunks are kept
            return {k: v for k, v in c.items() if k != "episodes"}

        if same(old.get("config", {})) == same(cfg):
            done = old.get("raw")
            for name in ("base", "rollout"):  # chunks past --episodes are not this run's
                done[name] = {k: v for k, v in done[name].items() if int(k) < a.episodes}
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, check=False).stdout.strip()
    except OSError:  # pragma: no cover
        commit = ""

    def save(res, summary=None):
        doc = {"config": cfg, "command": "python -m sim.rollout " + " ".join(
            argv if argv is not None else sys.argv[1:]), "commit": commit, "raw": res}
        if summary:
            doc.update({k: v for k, v in summary.items() if k != "raw"})
        tmp = out.with_suffix(".tmp")
        tmp.write_text(json.dumps(doc))
        os.replace(tmp, out)

    r = evaluate_rollout(sc, lr, base=a.base, episodes=a.episodes, seed=a.seed,
                         chunk=a.chunk, progress=save, done=done, horizon=a.horizon,
                         futures=a.futures, neighbourhood=a.neighbourhood, k_se=a.k_se)
    save(r["raw"], r)
    if a.summary:
        write_summary(Path(a.summary), {k: v for k, v in r.items() if k != "raw"}, cfg,
                      "python -m sim.rollout " + " ".join(
                          argv if argv is not None else sys.argv[1:]), commit)
    p = r["paired"]
    print(f"{sc.name} {a.base}: base {r['base']['J']:.2f} ± {r['base']['J_se']:.2f}, rollout "
          f"{r['rollout']['J']:.2f} ± {r['rollout']['J_se']:.2f}, paired {p['diff']:+.2f} ± "
          f"{p['diff_se']:.2f} (×{p['ratio']:.3f}), {r['decision_ms']:.1f} ms CPU a "
          f"plant-slot, {100 * r['changed_share']:.0f} % of decisions changed, "
          f"{r['episodes']} episodes")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
