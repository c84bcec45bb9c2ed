"""Modified Kalman filter at the controller (paper eqs. 4–6, one-slot delay).

Plain functions over numpy arrays with an optional leading batch axis B. At the
start of slot t the controller holds the prior x̂(t), P(t); at the end of slot t
it updates on the sensor rows that arrived and predicts to t+1.

- :func:`update`, :func:`predict`, :func:`step`: the covariance form, batched (the
  simulator and training).
- :class:`LoopFilter`: the square-root form for one loop (the service's slot path). It
  carries a lower-triangular factor R of P = R Rᵀ and moves it by orthogonal
  transforms, so P is symmetric and positive semi-definite by construction through
  outages of any length, and bounds x̂ and P where float arithmetic would overflow
  (:data:`P_MAX`, :data:`X_MAX`). :func:`sqrt_step` is its batched twin.
- :class:`CovarianceLoopFilter`: the covariance form for one loop, kept as the reference.

Nothing here does I/O or keeps time.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import lapack

from .kernels import OK as _KERNEL_OK
from .kernels import REDO as _KERNEL_REDO

#: Bound on the eigenvalues of P (the singular values of R are held at ≤ √P_MAX = 1e12).
#: Normal evaluation episodes stay below Tr(P) = 1e10 (docs/model.md, "Estimator
#: numerics"); float32 ends at 3.4e38.
P_MAX = 1e24
#: Bound on each component of x̂. Normal evaluation episodes stay below 5e18 (csi_greedy's
#: loops run away: the true state is clipped to ±x_max, the estimator does not know it).
X_MAX = 1e30
#: Measurements and commands are held to ±Y_MAX on the bounded path, so that no
#: product overflows on the way to the bound on x̂.
Y_MAX = 1e150
_SIGMA_MAX = np.sqrt(P_MAX)
_X2_MAX = X_MAX * X_MAX
_FAR = 1e250  # a squared norm below this: the slot's arithmetic did not overflow


def update(x_hat, P, y, received, C, V):
    """Measurement update on the received rows only (Joseph form).

    Rows that did not arrive are decoupled exactly: their rows of C are zeroed
    and their block of S replaced by the identity, so the gain has zero columns
    for them and the result equals the textbook update on the received rows
    (S = C_r P C_rᵀ + V_rr). No row received leaves (x̂, P) unchanged.

    Parameters
    ----------
    x_hat : ndarray (B, K)
    P : ndarray (B, K, K)
    y : ndarray (B, M)
        Measurements; entries of rows not received are ignored.
    received : ndarray (B, M) of bool
    C : ndarray (M, K)
    V : ndarray (M, M)

    Returns
    -------
    x_est : ndarray (B, K)
    P_est : ndarray (B, K, K)
    """
    mask = received.astype(np.float64)
    Cm = mask[:, :, None] * C[None]  # C_r, zero rows elsewhere
    PCt = P @ np.swapaxes(Cm, 1, 2)  # P C_rᵀ, (B, K, M)
    # S = C_r P C_rᵀ + V_rr, identity on the rows not received
    S = Cm @ PCt + mask[:, :, None] * V[None] * mask[:, None, :]
    S = S + np.eye(C.shape[0])[None] * (1.0 - mask)[:, None, :]
    # K = (solve(S, C_r P))ᵀ
    Kg = np.swapaxes(np.linalg.solve(S, np.swapaxes(PCt, 1, 2)), 1, 2)
    # rows not received may hold anything (even NaN): they never enter the update
    innov = np.where(received, y - np.einsum("mk,bk->bm", C, x_hat), 0.0)
    x_est = x_hat + np.einsum("bkm,bm->bk", Kg, innov)
    # P_est = (I − K C_r) P (I − K C_r)ᵀ + K V_rr Kᵀ
    I_KC = np.eye(P.shape[-1])[None] - Kg @ Cm
    Vr = mask[:, :, None] * V[None] * mask[:, None, :]
    P_est = I_KC @ P @ np.swapaxes(I_KC, 1, 2) + Kg @ Vr @ np.swapaxes(Kg, 1, 2)
    P_est = 0.5 * (P_est + np.swapaxes(P_est, 1, 2))
    none = ~received.any(axis=1)
    if none.any():
        x_est[none] = x_hat[none]
        P_est[none] = P[none]
    return x_est, P_est


def predict(x_est, P_est, A, B, u_rx, W):
    """Prior of the next slot: x̂(t+1) = A x̂_est + B u_rx(t), P(t+1) = A P_est Aᵀ + W.

    Parameters
    ----------
    x_est : ndarray (B, K)
    P_est : ndarray (B, K, K)
    A : ndarray (K, K)
    B : ndarray (K, N)
    u_rx : ndarray (B, N)
    W : ndarray (K, K)
    """
    x_next = x_est @ A.T + u_rx @ B.T
    P_next = A[None] @ P_est @ A.T[None] + W[None]
    return x_next, 0.5 * (P_next + np.swapaxes(P_next, 1, 2))


def step(x_hat, P, y, received, u_rx, A, B, C, V, W):
    """Update on slot t's received rows, then predict to slot t+1."""
    x_est, P_est = update(x_hat, P, y, received, C, V)
    return predict(x_est, P_est, A, B, u_rx, W)


# ---------------------------------------------------------------------------- one loop


class CovarianceLoopFilter:
    """The covariance-form mKF of one loop: the reference for :class:`LoopFilter`.

    It loses positive definiteness (or its Cholesky solve fails) once P has grown
    past about 1e20, after some 300 slots without packets at 5×5×5; use
    :class:`LoopFilter` on a slot path.

    Same result as :func:`step` with B = 1 (to rounding), at a fraction of its
    cost: the received rows are taken by index (the rows of C and the block of V
    of each received set are kept once made), ``np.dot`` on 2-D arrays and a
    Cholesky solve of S (SPD: V is). Holds the model only, no estimate.

    Parameters
    ----------
    A : ndarray (K, K)
    B : ndarray (K, N)
    C : ndarray (M, K)
    V : ndarray (M, M)
    W : ndarray (K, K)
    """

    def __init__(self, A, B, C, V, W):
        self.A, self.B, self.C, self.V, self.W = (
            np.ascontiguousarray(a, dtype=np.float64) for a in (A, B, C, V, W))
        self.At = np.ascontiguousarray(self.A.T)
        self._rows: dict[bytes, tuple] = {}

    def _received(self, received):
        key = np.packbits(received).tobytes()
        rows = self._rows.get(key)
        if rows is None:
            r = np.flatnonzero(received)
            Cr = np.ascontiguousarray(self.C[r])
            rows = (r, Cr, np.ascontiguousarray(Cr.T),
                    np.ascontiguousarray(self.V[np.ix_(r, r)]))
            self._rows[key] = rows
        return rows

    def update(self, x_hat, P, y, received):
        """Measurement update on the received rows (Joseph form).

        x_hat (K,), P (K, K), y (M,), received (M,) bool → x_est (K,), P_est (K, K).
        """
        if not received.any():
            return x_hat, P
        dot = np.dot
        r, Cr, Crt, Vr = self._received(received)
        PCt = dot(P, Crt)  # P C_rᵀ, (K, m)
        # S = C_r P C_rᵀ + V_rr
        S = dot(Cr, PCt) + Vr
        # K = P C_rᵀ S⁻¹: solve S Kᵀ = C_r P (S SPD, Cholesky)
        _, KgT, info = lapack.dposv(S, PCt.T)
        if info != 0:  # S not numerically positive definite: a general solve
            KgT = np.linalg.solve(S, PCt.T)
        Kg = KgT.T
        x_est = x_hat + dot(Kg, y[r] - dot(Cr, x_hat))
        # P_est = (I − K C_r) P (I − K C_r)ᵀ + K V_rr Kᵀ
        I_KC = -dot(Kg, Cr)
        I_KC.flat[:: I_KC.shape[0] + 1] += 1.0
        P_est = dot(dot(I_KC, P), I_KC.T) + dot(dot(Kg, Vr), KgT)
        return x_est, 0.5 * (P_est + P_est.T)

    def predict(self, x_est, P_est, u_rx):
        """x̂(t+1) = A x̂_est + B u_rx, P(t+1) = A P_est Aᵀ + W; x (K,), P (K, K), u (N,)."""
        dot = np.dot
        x_next = dot(self.A, x_est) + dot(self.B, u_rx)
        P_next = dot(dot(self.A, P_est), self.At) + self.W
        return x_next, 0.5 * (P_next + P_next.T)

    def step(self, x_hat, P, y, received, u_rx):
        """Update on slot t's received rows, then predict to slot t+1 (no batch axis)."""
        x_est, P_est = self.update(x_hat, P, y, received)
        return self.predict(x_est, P_est, u_rx)


# ------------------------------------------------------------------ square-root form


def cov(R):
    """P = R Rᵀ, exactly symmetric.

    Parameters
    ----------
    R : ndarray (..., K, K)

    Returns
    -------
    P : ndarray (..., K, K)
    """
    P = R @ np.swapaxes(R, -1, -2)
    return 0.5 * (P + np.swapaxes(P, -1, -2))


def factor(P):
    """A lower-triangular R with R Rᵀ = P, for any symmetric PSD P (singular included).

    From the eigendecomposition P = U Λ Uᵀ: eigenvalues below 0 (rounding) are read as 0
    and those above :data:`P_MAX` as P_MAX; U Λ^½ is made lower triangular by a QR of its
    transpose and its diagonal made non-negative, so for P positive definite R is the
    Cholesky factor of P (to rounding), and P = 0 gives R = 0.

    Parameters
    ----------
    P : ndarray (..., K, K)

    Returns
    -------
    R : ndarray (..., K, K)

    Raises
    ------
    ValueError
        P has NaN or inf entries.
    """
    P = np.asarray(P, dtype=np.float64)
    if not np.isfinite(P).all():
        raise ValueError("P has NaN or inf entries; expected a finite symmetric PSD matrix")
    w, U = np.linalg.eigh(0.5 * (P + np.swapaxes(P, -1, -2)))
    return _lower(U * np.sqrt(np.clip(w, 0.0, P_MAX))[..., None, :])


def _lower(F):
    """The lower-triangular R, diagonal ≥ 0, with R Rᵀ = F Fᵀ; F (..., K, K)."""
    # Fᵀ = Q T (T upper), so F Fᵀ = Tᵀ T
    R = np.swapaxes(np.linalg.qr(np.swapaxes(F, -1, -2), mode="r"), -1, -2)
    d = np.sign(np.diagonal(R, axis1=-2, axis2=-1))
    return R * np.where(d == 0.0, 1.0, d)[..., None, :]


def _tril_of_qr(Z):
    """The lower-triangular L (n, n) with L Lᵀ = Z Zᵀ, for a row-major Z (n, ≥ n), which
    is overwritten (a QR of Zᵀ; L may have negative diagonal entries)."""
    n = Z.shape[0]
    tri = _TRI.get(n)
    if tri is None:
        tri = _TRI.setdefault(n, np.tri(n))
    return lapack.dgeqrf(Z.T, overwrite_a=1)[0].T[:, :n] * tri


_TRI: dict[int, np.ndarray] = {}


def _bound_factor(R):
    """R (K, K) with its singular values held at ≤ √P_MAX, P's eigenvectors kept.
    Returns (R, None) where no bound acts, else (R, (U, f)): the eigenvectors of P held at
    the bound (K, k) and the factors (k,) by which their standard deviations shrank."""
    if np.vdot(R, R) <= P_MAX:  # Tr(P) bounds its largest eigenvalue
        return R, None
    U, s, _ = np.linalg.svd(R)
    held = s > _SIGMA_MAX
    if not held.any():
        return R, None
    # P = U diag(min(s, √P_MAX))² Uᵀ
    R = _tril_of_qr(U * np.minimum(s, _SIGMA_MAX))
    return R, (U[:, held], _SIGMA_MAX / s[held])


def _bound_estimate(x, R):
    """(x̂, R) bounded: P's eigenvalues at ≤ P_MAX, and x̂'s component along an eigenvector
    held there shrunk by the factor of its standard deviation, so that x̂ keeps its place
    in the prior (x̂ᵀP⁻¹x̂ unchanged: x̂ stays within what the next measurement can correct
    in float64); every component of x̂ at ±X_MAX. Returns (x̂, R, whether a bound acted)."""
    R, held = _bound_factor(R)
    if held is not None:
        U, shrink = held
        c = np.dot(U.T, x)
        x = x + np.dot(U, c * shrink - c)
    x, hit = _bound_vector(x, X_MAX)
    return x, R, hit or held is not None


def _bound_vector(x, bound):
    """x clipped to ±bound, NaN read as 0. Returns (x, whether the bound changed it)."""
    if np.vdot(x, x) <= bound * bound or (np.isfinite(x).all() and np.abs(x).max() <= bound):
        return x, False
    return np.clip(np.nan_to_num(x, nan=0.0, posinf=bound, neginf=-bound), -bound, bound), True


def _solve_lower(L, e):
    """z with L z = e for a lower-triangular L; least squares where L is singular."""
    d = np.abs(np.diagonal(L))
    if d.size and d.min() > 1e-300 * max(1.0, d.max()):
        z, info = lapack.dtrtrs(L, e, lower=1)
        if info == 0 and np.isfinite(z).all():
            return z
    return np.linalg.lstsq(L, e, rcond=None)[0]


class _Rows:
    """What a set of received rows needs, made once per set: the rows r (int64), C_r, the
    stack [C_r; A] and V_rr^½ (lower, C-contiguous)."""

    __slots__ = ("r", "m", "Cr", "CA", "Lv")

    def __init__(self, r, CA, Lv):
        self.r, self.m, self.CA = np.ascontiguousarray(r, dtype=np.int64), r.size, CA
        self.Lv = np.ascontiguousarray(Lv, dtype=np.float64)
        self.Cr = CA[: r.size]


class LoopFilter:
    """The square-root mKF of one loop, for the service's one-plant-per-request slot path.

    The estimate is (x̂, R) with P = R Rᵀ, R lower triangular (K, K) (its diagonal may
    take either sign; any square factor of P is accepted as input). A slot is one QR of
    a stacked pre-array (array form of the filter), with no inverse of P and no
    difference of covariances, so P stays symmetric and positive semi-definite by
    construction through outages of any length::

        [ V_rr^½   C_r R   0  ]          [ S^½     0    0 ]
        [   0      A R    W^½ ]  Θ   =   [ A K̄    R⁺   0 ]      (Θ orthogonal)

    with S = C_r P C_rᵀ + V_rr, K̄ = P C_rᵀ S^-ᵀᐟ², R⁺ R⁺ᵀ = P(t+1) and
    x̂(t+1) = A x̂ + B u_rx + A K̄ S^-½ (y_r − C_r x̂): in exact arithmetic the filter of
    SPEC §2 (the tests hold the two equal on the normal regime). No row received is the
    prediction alone ([A R  W^½] Θ = [R⁺  0]).

    Saturation. Where uncertainty grows past what the arithmetic can carry, the result
    is bounded so that x̂ and P stay finite, also cast to float32: the singular values of
    R are held at √:data:`P_MAX` (P's eigenvalues at ≤ P_MAX = 1e24, its eigenvectors
    kept), and x̂'s component along each eigenvector held there shrinks by the same
    factor as its standard deviation (x̂ᵀP⁻¹x̂ unchanged, so that the next measurement
    can still correct x̂ in float64); each component of x̂ is held at ±:data:`X_MAX` =
    1e30, measurements and commands at ±:data:`Y_MAX` (NaN in an input is read as 0).
    Normal evaluation episodes stay below Tr(P) = 1e10 and |x̂| = 5e18. :meth:`step` and
    :meth:`predict` return ``diverged=True`` for a slot in which a bound changed the
    result; with every eigenvalue of A outside the unit circle that holds from about 270
    slots into a sensor outage at 5×5×5 until packets return. The filter never returns
    inf or NaN; inputs beyond about 1e150 may raise numpy's overflow warning on the way
    to the bounded answer.

    The rows of C, V_rr^½ and [C_r; A] of each received set are kept once made (the
    256 most recent sets). One instance per loop: the QR works in buffers of the
    instance, so an instance must not be stepped from two threads at once.

    With ``kernels`` (:func:`wncs.kernels.compiled`) a slot runs the compiled
    :func:`wncs.kernels.sqrt_slot` (the same factorisation by Householder reflections in
    plain loops) and only the bounds, when they act, run here; without, LAPACK's QR.
    The two agree to rounding (tests/test_kernels.py).

    Parameters
    ----------
    A : ndarray (K, K)
    B : ndarray (K, N)
    C : ndarray (M, K)
    V : ndarray (M, M)
        Positive definite.
    W : ndarray (K, K)
        Positive semi-definite.
    kernels : wncs.kernels.Compiled, optional
    """

    _MAX_SETS = 256

    def __init__(self, A, B, C, V, W, kernels=None):
        self.A, self.B, self.C, self.V, self.W = (
            np.ascontiguousarray(a, dtype=np.float64) for a in (A, B, C, V, W))
        K, M = self.A.shape[0], self.C.shape[0]
        self.K = K
        self.Lw = np.ascontiguousarray(factor(self.W))  # W^½, lower
        self.kernels = kernels
        # the kernel's work arrays (Zᵀ and a vector) and what a prediction passes for y, Q
        self._T = np.zeros((M + 2 * K, M + K))
        self._wv = np.zeros(M + K)
        self._y0 = np.zeros(M)
        self._Q0 = np.zeros((K, K))
        self._costs = np.zeros(2)
        diagonal = np.array_equal(self.V, np.diag(np.diagonal(self.V)))
        self._sqrt_v = np.sqrt(np.clip(np.diagonal(self.V), 0.0, None)) if diagonal else None
        self._tri = np.tri(K)
        self._sets: dict[bytes, _Rows] = {}
        self._no_row = np.zeros(M, dtype=bool)
        self._none = self._make_rows(np.flatnonzero(self._no_row))
        # per number of received rows m: the pre-array's constant part and a work buffer,
        # both (m+K, m+2K), row-major: the transpose (column-major) goes to LAPACK
        self._pre, self._work = [], []
        for m in range(M + 1):
            pre = np.zeros((m + K, m + 2 * K))
            pre[m:, m + K:] = self.Lw
            self._pre.append(pre)
            self._work.append(np.empty_like(pre))

    def _rows(self, received):
        key = received.tobytes()
        rows = self._sets.get(key)
        if rows is None:
            if len(self._sets) >= self._MAX_SETS:
                del self._sets[next(iter(self._sets))]
            rows = self._sets[key] = self._make_rows(np.flatnonzero(received))
        return rows

    def _make_rows(self, r):
        if self._sqrt_v is not None:  # V diagonal
            Lv = np.diag(self._sqrt_v[r])
        else:
            Vr = self.V[np.ix_(r, r)]
            try:
                Lv = np.linalg.cholesky(Vr)
            except np.linalg.LinAlgError:  # V_rr only semi-definite
                Lv = factor(Vr)
        return _Rows(r, np.concatenate((self.C[r], self.A)), Lv)

    def step(self, x_hat, R, y, received, u_rx):
        """Update on slot t's received rows, then predict to slot t+1 (one QR).

        Parameters
        ----------
        x_hat : ndarray (K,)
        R : ndarray (K, K)
            Factor of the prior P = R Rᵀ.
        y : ndarray (M,)
            Measurements; entries of rows not received are ignored.
        received : ndarray (M,) of bool
        u_rx : ndarray (N,)

        Returns
        -------
        x_next : ndarray (K,)
        R_next : ndarray (K, K)
            Lower triangular, P(t+1) = R_next R_nextᵀ.
        diverged : bool
            A bound (see the class) changed the result.
        """
        return self._slot(self._rows(received), x_hat, R, y, received, u_rx)

    def _slot(self, rows, x_hat, R, y, received, u_rx):
        if self.kernels is not None:
            x, R, _, _, _, diverged = self._slot_kernel(rows, x_hat, R, y, received, u_rx, None)
            return x, R, diverged
        m = rows.m
        n = m + self.K
        Z = self._work[m]
        np.copyto(Z, self._pre[m])
        if m:
            Z[:m, :m] = rows.Lv
        # [C_r R; A R]
        Z[:, m:n] = np.dot(rows.CA, R)
        qr, _, _, info = lapack.dgeqrf(Z.T, overwrite_a=1)
        L = qr.T  # lower part: the post-array; above the diagonal: Householder vectors
        x_next = np.dot(self.A, x_hat) + np.dot(self.B, u_rx)
        if m:
            # x̂(t+1) += A K̄ S^-½ (y_r − C_r x̂); S^½ = L[:m, :m]
            z, info_s = lapack.dtrtrs(qr[:, :m], y[rows.r] - np.dot(rows.Cr, x_hat), trans=1)
            info |= info_s
            x_next += np.dot(L[m:, :m], z)
        R_next = L[m:, m:n] * self._tri
        xx, rr = np.dot(x_next, x_next), np.vdot(R_next, R_next)
        if info == 0 and xx <= _X2_MAX and rr <= P_MAX:  # Tr(P) bounds its eigenvalues
            return x_next, R_next, False
        if info == 0 and xx < _FAR and rr < _FAR:  # beyond a bound, but no overflow
            return _bound_estimate(x_next, R_next)
        return self._bounded(x_hat, R, y, received, u_rx, predict=True)

    def step_prior(self, x_hat, R, y, received, u_rx, Q):
        """:meth:`step`, and the next slot's P = R Rᵀ and its costs x̂ᵀQx̂, Tr(QP).

        Returns
        -------
        x_next : ndarray (K,)
        R_next, P_next : ndarray (K, K)
        state_cost, estimation_cost : float
        diverged : bool
        """
        rows = self._rows(received)
        if self.kernels is not None:
            return self._slot_kernel(rows, x_hat, R, y, received, u_rx, Q)
        x, R, diverged = self._slot(rows, x_hat, R, y, received, u_rx)
        return (x, R, *self.prior(x, R, Q), diverged)

    def prior(self, x_hat, R, Q):
        """P = R Rᵀ and the costs of the prior (x̂, P): (P (K, K), x̂ᵀQx̂, Tr(QP))."""
        if self.kernels is not None:
            P, c = np.empty((self.K, self.K)), self._costs
            f = np.ascontiguousarray
            self.kernels.cov_costs(f(R, dtype=np.float64), f(x_hat, dtype=np.float64),
                                   f(Q, dtype=np.float64), P, c)
            return P, float(c[0]), float(c[1])
        P = self.cov(R)
        # wncs.cost.cost_parts, unbatched: finite exactly when every entry of x̂ and P is
        # (and the sums do not overflow)
        return P, float(x_hat @ Q @ x_hat), float(np.einsum("ij,ji->", Q, P))

    def _slot_kernel(self, rows, x_hat, R, y, received, u_rx, Q):
        """:meth:`_slot` on the compiled kernel: (x, R, P, state, estimation, diverged),
        P and the costs None when ``Q`` is None (not formed then)."""
        K = self.K
        y = self._y0 if y is None else y
        with_prior = Q is not None
        Q = Q if with_prior else self._Q0
        # the kernel takes C-contiguous float64 only (refusing costs more than a copy)
        x_hat, R, u_rx, y, Q = (a if a.flags.c_contiguous and a.dtype == np.float64
                                else np.ascontiguousarray(a, dtype=np.float64)
                                for a in (x_hat, R, u_rx, y, Q))
        x, Rn, P, costs = np.empty(K), np.empty((K, K)), np.empty((K, K)), self._costs
        status = self.kernels.sqrt_slot(self._T, self._wv, rows.m, K, rows.Lv, self.C, rows.r,
                                        R, self.A, self.Lw, x_hat, self.B, u_rx, y, Q, x, Rn,
                                        P, costs)
        if status == _KERNEL_OK:
            diverged = False
        elif status == _KERNEL_REDO:
            x, Rn, diverged = self._bounded(x_hat, R, y, received, u_rx, predict=True)
        else:
            x, Rn, diverged = _bound_estimate(x, Rn)
        if not with_prior:
            return x, Rn, None, None, None, diverged
        if status != _KERNEL_OK:
            P, s, e = self.prior(x, Rn, Q)
            return x, Rn, P, s, e, diverged
        return x, Rn, P, float(costs[0]), float(costs[1]), diverged

    def update(self, x_hat, R, y, received):
        """Measurement update on the received rows; no row received: (x̂, R) unchanged.

        x_hat (K,), R (K, K), y (M,), received (M,) bool → x_est (K,), R_est (K, K)
        (lower triangular, P_est = R_est R_estᵀ). Bounded as :meth:`step` is.
        """
        if not received.any():
            return x_hat, R
        rows = self._rows(received)
        m = rows.m
        # [ V_rr^½  C_r R ]  Θ  =  [ S^½  0     ]
        # [   0       R   ]        [ K̄    R_est ]
        Z = np.zeros((m + self.K, m + self.K))
        Z[:m, :m] = rows.Lv
        Z[:m, m:] = np.dot(rows.Cr, R)
        Z[m:, m:] = R
        qr, _, _, info = lapack.dgeqrf(Z.T, overwrite_a=1)
        L = qr.T
        z, info_s = lapack.dtrtrs(qr[:, :m], y[rows.r] - np.dot(rows.Cr, x_hat), trans=1)
        # x̂_est = x̂ + K̄ S^-½ (y_r − C_r x̂)
        x_est = x_hat + np.dot(L[m:, :m], z)
        R_est = L[m:, m:] * self._tri
        xx, rr = np.dot(x_est, x_est), np.vdot(R_est, R_est)
        if info == 0 and info_s == 0 and xx <= _X2_MAX and rr <= P_MAX:
            return x_est, R_est
        if info == 0 and info_s == 0 and xx < _FAR and rr < _FAR:
            return _bound_estimate(x_est, R_est)[:2]
        return self._bounded(x_hat, R, y, received, None, predict=False)[:2]

    def predict(self, x_est, R_est, u_rx):
        """x̂(t+1) = A x̂_est + B u_rx, P(t+1) = A P_est Aᵀ + W, by the factor.

        x_est (K,), R_est (K, K), u_rx (N,) → x_next (K,), R_next (K, K), diverged.
        """
        return self._slot(self._none, x_est, R_est, None, self._no_row, u_rx)

    def cov(self, R):
        """P = R Rᵀ: (K, K), symmetric, PSD and finite (‖P‖ ≤ P_MAX for R from the filter)."""
        P = np.dot(R, R.T)
        P += P.T  # the overlap is buffered: exactly symmetric
        P *= 0.5
        return P

    def factor(self, P):
        """R (lower triangular) with R Rᵀ = P for any symmetric PSD P, singular included
        (P = 0 is the usual start); eigenvalues above P_MAX are held at P_MAX. For
        creating and restoring a loop, not for the slot path (:func:`factor`)."""
        return np.ascontiguousarray(factor(P))

    def _bounded(self, x_hat, R, y, received, u_rx, predict):
        """The slot again on bounded inputs, with the bounds applied after each part."""
        x, hit = _bound_vector(np.asarray(x_hat, dtype=np.float64), X_MAX)
        # a factor from outside may be anything: entries up to Y_MAX cannot overflow below
        R, b = _bound_vector(np.asarray(R, dtype=np.float64), Y_MAX)
        hit |= b
        K = self.K
        if received.any():
            rows = self._rows(received)
            m = rows.m
            y_r, b = _bound_vector(np.asarray(y, dtype=np.float64)[rows.r], Y_MAX)
            hit |= b
            Z = np.zeros((m + K, m + K))
            Z[:m, :m] = rows.Lv
            Z[:m, m:] = np.dot(rows.Cr, R)
            Z[m:, m:] = R
            L = _tril_of_qr(Z)
            z = _solve_lower(L[:m, :m], y_r - np.dot(rows.Cr, x))
            x, b = _bound_vector(x + np.dot(L[m:, :m], z), X_MAX)
            hit |= b
            R = L[m:, m:]
        if predict:
            u, b = _bound_vector(np.asarray(u_rx, dtype=np.float64), Y_MAX)
            hit |= b
            x, b = _bound_vector(np.dot(self.A, x) + np.dot(self.B, u), X_MAX)
            hit |= b
            R = _tril_of_qr(np.hstack([np.dot(self.A, R), self.Lw]))
        x, R, b = _bound_estimate(x, np.ascontiguousarray(R))
        return x, R, hit or b


def sqrt_step(x_hat, R, y, received, u_rx, A, B, C, V, W):
    """Batched :meth:`LoopFilter.step`: update on slot t's received rows, then predict.

    Rows not received are decoupled exactly as in :func:`update` (zero rows of C, V_rr
    bordered by the identity), so one QR per plant serves every received set.

    Parameters
    ----------
    x_hat : ndarray (B, K)
    R : ndarray (B, K, K)
        Factors of the priors, P = R Rᵀ.
    y : ndarray (B, M)
    received : ndarray (B, M) of bool
    u_rx : ndarray (B, N)
    A, B, C, V, W : the model, as for :class:`LoopFilter`

    Returns
    -------
    x_next : ndarray (B, K)
    R_next : ndarray (B, K, K)
        Lower triangular.
    diverged : ndarray (B,) of bool
    """
    Bt, K = x_hat.shape
    M = C.shape[0]
    mask = received.astype(np.float64)
    # V_rr^½ bordered by the identity on the rows not received
    Vm = mask[:, :, None] * V[None] * mask[:, None, :] + np.eye(M)[None] * (1.0 - mask)[:, None, :]
    Cm = mask[:, :, None] * C[None]
    Z = np.zeros((Bt, M + K, M + 2 * K))
    Z[:, :M, :M] = np.linalg.cholesky(Vm)
    Z[:, :M, M:M + K] = Cm @ R
    Z[:, M:, M:M + K] = A[None] @ R
    Z[:, M:, M + K:] = factor(W)[None]
    L = np.swapaxes(np.linalg.qr(np.swapaxes(Z, 1, 2), mode="r"), 1, 2)
    innov = np.where(received, y - x_hat @ C.T, 0.0)
    z = np.linalg.solve(L[:, :M, :M], innov[:, :, None])[:, :, 0]
    x_next = x_hat @ A.T + u_rx @ B.T + np.einsum("bkm,bm->bk", L[:, M:, :M], z)
    R_next = np.tril(L[:, M:, M:])
    diverged = np.zeros(Bt, dtype=bool)
    xx = np.einsum("bk,bk->b", x_next, x_next)
    rr = np.einsum("bij,bij->b", R_next, R_next)
    for b in np.flatnonzero(~((xx <= _X2_MAX) & (rr <= P_MAX))):  # as LoopFilter.step
        if xx[b] < _FAR and rr[b] < _FAR:
            x_next[b], R_next[b], diverged[b] = _bound_estimate(x_next[b], R_next[b])
        else:
            x_next[b], R_next[b], diverged[b] = LoopFilter(A, B, C, V, W)._bounded(
                x_hat[b], R[b], y[b], received[b], u_rx[b], predict=True)
    return x_next, R_next, diverged
