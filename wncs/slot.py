"""One plant's decision on the slot path: :meth:`wncs.policies.Policy.act` for B = 1.

The service decides one plant at a time on unbatched arrays. :class:`OnePlant` gives each
baseline policy's schedule and commands for one plant as ``Policy.act`` does for a batch
of one, on the compiled kernels of :mod:`wncs.kernels` where they are compiled (κ(G), the
schedule-aware gain, the matching) and on the numpy functions otherwise; the matching is
:func:`wncs.matching.assign` (scipy's assignment solver) on the references and
:func:`wncs.kernels.assign` (the same solver, the same assignment) on the kernels.
:class:`GcaMatch` is what follows the GCA actor in one kernel call: κ(G) ⊙ a_com, the
matching, the pairs ≤ 1e-6 dropped and the commands of the scheduled actuators. A
scheduler without a one-plant form here (the randomised ones, which keep memory) runs its batched
``schedule`` on a batch of one.

Nothing here keeps state between slots; one :class:`OnePlant` may serve the plants that
share a policy.
"""

from __future__ import annotations

import functools

import numpy as np

from .channel import snr
from .mappings import knowledge, priority_allocation, success_weights
from .matching import DROP_BELOW, assign
from .policies import (
    AlternatingAoI,
    AoIGreedy,
    CSIGreedy,
    LinearController,
    Observation,
    Policy,
    RoundRobin,
    SubsetController,
    SuccessAwareAoI,
    ValueOfInformation,
)
from .scenario import Scenario


@functools.lru_cache(maxsize=256)
def _radio(p_max_dbm: float, noise_dbm: float, rate: float, blocklength: float) -> tuple:
    """(P_max/σ², b/l, l) as the kernel takes them."""
    return float(snr(1.0, p_max_dbm, noise_dbm)), float(rate), float(blocklength)


def success(sc: Scenario, G, kernels=None):
    """κ(G) = 1 − ε(γ) of one plant, (M+N, L) from the CSI G (M+N, L)."""
    if kernels is None:
        return success_weights(sc, G)
    out = np.empty(G.shape)
    scale, rate, blocklength = _radio(sc.p_max_dbm, sc.noise_dbm, sc.rate, sc.blocklength)
    if not (G.flags.c_contiguous and G.dtype == np.float64):  # the slot path's CSI is
        G = np.ascontiguousarray(G, dtype=np.float64)
    kernels.success(G, scale, rate, blocklength, out)
    return out


def kappa(kind: str, sc: Scenario, G, kernels=None):
    """κ(G) of the knowledge-assisted embedding (:func:`wncs.mappings.knowledge`), one
    plant."""
    if kind == "success":
        return success(sc, G, kernels)
    return knowledge(kind, sc, G[None])[0]


class Matcher:
    """MBGM of one (Dn, L) problem on the kernel (:func:`wncs.kernels.assign`) with its
    work arrays held here; :func:`wncs.matching.assign` where ``kernels`` is None. One
    matcher serves one thread at a time."""

    def __init__(self, Dn: int, L: int, kernels=None):
        self.kernels = kernels
        n = 4 * max(Dn, L)
        self._work, self._iwork = np.empty(n), np.empty(n, dtype=np.int64)
        self._bwork = np.empty(n, dtype=bool)
        self.ch = np.empty(Dn, dtype=np.int64)  # the channels of the last call, −1 none

    def __call__(self, w, drop_below: float = DROP_BELOW):
        """D (Dn, L) bool, a fresh array: the assignment of the weights w (Dn, L)."""
        k = self.kernels
        if k is not None:
            if not (w.flags.c_contiguous and w.dtype == np.float64):
                w = np.ascontiguousarray(w, dtype=np.float64)
            D = np.empty(w.shape, dtype=bool)
            if k.assign(w, drop_below, self._work, self._iwork, self._bwork, D, self.ch):
                return D
        return assign(w, drop_below)  # the reference (raises on weights that are not finite)


class GcaMatch:
    """What follows the GCA actor in one plant's slot, κ(G) = 1 − ε(γ) (knowledge
    ``success``): the weights a_com ⊙ κ(G), MBGM with pairs ≤ 1e-6 dropped, and the
    commands a_ctrl of the actuators that got a channel, 0 for the others. One kernel
    call (:func:`wncs.kernels.gca_match`) where ``kernels`` is given, else the numpy
    references (:func:`success`, :func:`wncs.matching.assign`), with the same result."""

    def __init__(self, sc: Scenario, kernels=None):
        self.sc, self.kernels = sc, kernels
        self._radio = _radio(sc.p_max_dbm, sc.noise_dbm, sc.rate, sc.blocklength)
        self._matcher = Matcher(sc.D, sc.L, kernels)
        self._W = np.empty((sc.D, sc.L))

    def __call__(self, a_com, a_ctrl, G):
        """(D (M+N, L) bool, u (N,)), fresh arrays; a_com (M+N, L) and a_ctrl (N,) the
        actor's outputs, G (M+N, L) the CSI. Commands that are not finite are returned as
        they are (the caller checks them); weights that are not finite raise ValueError."""
        k = self.kernels
        sc = self.sc
        if k is not None:
            f = np.ascontiguousarray
            m = self._matcher
            D = np.empty((sc.D, sc.L), dtype=bool)
            u = np.empty(sc.N)
            st = k.gca_match(f(G, dtype=np.float64), *self._radio,
                             f(a_com, dtype=np.float64), f(a_ctrl, dtype=np.float64), sc.M,
                             DROP_BELOW, m._work, m._iwork, m._bwork, self._W, D, m.ch, u)
            if st != 1:
                return D, u
            # weights that are not finite: the reference says why
        w = a_com * success(sc, G)
        D = assign(w, DROP_BELOW)
        return D, np.where(D[sc.M:].any(axis=1), a_ctrl, 0.0)


class OnePlant:
    """``policy.act`` for one plant, split into :meth:`schedule` and :meth:`control`.

    Parameters
    ----------
    policy : wncs.policies.Policy
    kernels : wncs.kernels.Compiled, optional
    """

    def __init__(self, policy: Policy, kernels=None):
        self.policy = policy
        self.sc = sc = policy.sc
        self.kernels = kernels
        sched, ctrl = policy.scheduler, policy.controller
        self._schedule = {
            SuccessAwareAoI: self._sa_aoi, ValueOfInformation: self._voi,
            AlternatingAoI: self._alt_aoi, CSIGreedy: self._csi_greedy,
            AoIGreedy: self._aoi_greedy, RoundRobin: self._round_robin,
        }.get(type(sched), self._batched)
        if isinstance(ctrl, SubsetController):
            g = ctrl.gain
            self._G = np.ascontiguousarray(g.G, dtype=np.float64)
            self._H = np.ascontiguousarray(g.H, dtype=np.float64)
            self._control = self._subset
        elif isinstance(ctrl, LinearController):
            self._F = np.ascontiguousarray(ctrl.F, dtype=np.float64)
            self._control = self._linear
        else:
            self._control = self._batched_control
        self._v_diag = np.ascontiguousarray(np.diag(sc.V))
        self._M = sc.M
        self._assign = Matcher(sc.D, sc.L, kernels)

    # ---------------------------------------------------------------- schedulers
    def schedule(self, t: int, x_hat, P, u_prev, G, aoi):
        """The assignment D (M+N, L) bool of slot t; x_hat (K,), P (K, K), u_prev (N,),
        G (M+N, L), aoi (M+N,)."""
        return self._schedule(t, x_hat, P, u_prev, G, aoi)

    def _sa_aoi(self, t, x_hat, P, u_prev, G, aoi):
        # MBGM on (AoI_d + 1)·(1 − ε(γ_dl))
        w = success(self.sc, G, self.kernels)
        w *= (aoi + 1.0)[:, None]
        return self._assign(w, DROP_BELOW)

    def _alt_aoi(self, t, x_hat, P, u_prev, G, aoi):
        w = success(self.sc, G, self.kernels)
        w *= self.policy.scheduler.device_weights(aoi[None])[0][:, None]
        return self._assign(w, DROP_BELOW)

    def _voi(self, t, x_hat, P, u_prev, G, aoi):
        s = self.policy.scheduler
        sc = self.sc
        # v_m = c_m P Θ P c_mᵀ / (c_m P c_mᵀ + V_mm), v_n = (b_nᵀ S A x̂)² / (R_nn + b_nᵀ S b_n)
        PC = P @ sc.C.T
        v_s = np.einsum("km,kj,jm->m", PC, s.S, PC) / (np.einsum("mk,km->m", sc.C, PC)
                                                       + self._v_diag)
        v_a = (x_hat @ (sc.B.T @ s.SA).T) ** 2 / (np.diag(sc.R) + s.bSb)
        w = success(sc, G, self.kernels)
        w *= (np.concatenate([v_s, v_a]) + 1e-3)[:, None]
        return self._assign(w, DROP_BELOW)

    def _csi_greedy(self, t, x_hat, P, u_prev, G, aoi):
        return self._assign(G, -np.inf)  # every matched pair kept

    def _aoi_greedy(self, t, x_hat, P, u_prev, G, aoi):
        return priority_allocation(aoi[None], G[None])[0]

    def _round_robin(self, t, x_hat, P, u_prev, G, aoi):
        Dn, L = G.shape
        D = np.zeros((Dn, L), dtype=bool)
        D[(t + np.arange(L)) % Dn, np.arange(L)] = True
        return D

    def _batched(self, t, x_hat, P, u_prev, G, aoi):
        return self.policy.scheduler.schedule(_obs(t, x_hat, P, u_prev, G, aoi))[0]

    # ---------------------------------------------------------------- controllers
    def control(self, x_hat, D):
        """u (N,): the commands, zero for actuators without a channel in D."""
        scheduled = D[self._M:].any(axis=1)
        if self.policy.no_contention:
            scheduled = np.ones_like(scheduled)
        return self._control(x_hat, scheduled)

    def _linear(self, x_hat, scheduled):
        u = -(self._F @ x_hat)
        u[~scheduled] = 0.0
        return u

    def _subset(self, x_hat, scheduled):
        k = self.kernels
        if k is not None:
            N = scheduled.shape[0]
            u = np.empty(N)
            if not (x_hat.flags.c_contiguous and x_hat.dtype == np.float64):
                x_hat = np.ascontiguousarray(x_hat, dtype=np.float64)
            if k.subset_gain(self._G, self._H, x_hat, np.ascontiguousarray(scheduled),
                             np.empty((N, N + 1)), u):
                return u
        # the reference (raises where G_SS is singular)
        return np.where(scheduled, self.policy.controller.gain(x_hat[None], scheduled[None])[0],
                        0.0)

    def _batched_control(self, x_hat, scheduled):
        obs = Observation(t=np.zeros(1, dtype=np.int64), x_hat=x_hat[None], P=None,
                          u_prev=None, csi=None, aoi=None)
        return np.where(scheduled, self.policy.controller.control(obs, scheduled[None])[0],
                        0.0)


def _obs(t, x_hat, P, u_prev, G, aoi) -> Observation:
    return Observation(t=np.array([t]), x_hat=x_hat[None], P=P[None], u_prev=u_prev[None],
                       csi=G[None], aoi=aoi[None])
