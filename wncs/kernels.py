"""Compiled slot kernels: the arithmetic the service runs every slot, in plain loops.

What a slot of one plant computes, written as loops into arrays the caller holds, so that
a compiled kernel allocates nothing and calls no library per element (SPEC §9: a numba
kernel with ``np.linalg`` inside is barely faster than numpy):

- :func:`sqrt_slot`: the square-root mKF of :class:`wncs.estimator.LoopFilter` (update
  on the received rows and predict, one LQ factorisation of the stacked pre-array by
  Householder reflections), P = R Rᵀ and the slot's x̂ᵀQx̂ and Tr(QP); it says when the
  bounds of the filter act, which the numpy reference then applies;
- :func:`success`: κ(G) = 1 − ε(γ) of every (device, channel) pair
  (:func:`wncs.mappings.success_weights` for one plant);
- :func:`subset_gain`: the schedule-aware LQR command over the scheduled actuators
  (:class:`wncs.lqr.SubsetGain` for one plant);
- :func:`assign`: MBGM, the maximum-weight assignment of devices to channels by the same
  solver as scipy's ``linear_sum_assignment`` (the same assignment, ties included), pairs
  at or below the drop threshold left out (:func:`wncs.matching.assign`);
- :func:`gca_match`: what follows the GCA actor in one call: κ(G), a_com ⊙ κ(G), MBGM,
  the drop and the commands of the scheduled actuators.

The functions here are plain Python and are the kernels' source; :func:`warm` compiles
them with numba (from a cache where one is usable) and :func:`compiled` hands out the
compiled versions. Where numba is missing, disabled or fails to compile, ``compiled()``
is None and the callers run the numpy references: a failing dependency costs speed,
never a slot. The numpy functions stay the readable reference; tests/test_kernels.py
holds each kernel equal to the one it replaces.

Compilation never happens on a slot path: :func:`warm` compiles every kernel for the
one signature it is called with (float64 C arrays, int64 scalars) and is meant to run
at start. A cache directory that is missing, read-only or stale is read where it can be
and otherwise left alone (compiled in memory instead). No I/O here other than numba's
cache files, no clocks.
"""

from __future__ import annotations

import math
import os

#: Bounds of wncs.estimator (repeated here: this module imports nothing of wncs).
P_MAX = 1e24
X_MAX = 1e30
_X2_MAX = X_MAX * X_MAX
_FAR = 1e250
_LOG2E = 1.4426950408889634
_SQRT1_2 = 0.7071067811865476

#: Where the compiled kernels are cached unless the caller names a directory: beside the
#: package (the image fills it at build time; it may be read-only at run time).
DEFAULT_CACHE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "__pycache__",
                             "numba")

#: What :func:`sqrt_slot` returns.
OK = 0  # the result stands
BOUND = 1  # beyond a bound, but finite: the reference bounds the estimate
REDO = 2  # overflow or a singular S^½: the reference takes the slot again, bounded


# ---------------------------------------------------------------------------- the mKF


def sqrt_slot(T, w, m, K, Lv, C, r, R, A, Lw, x_hat, B, u, y, Q, x_out, R_out, P_out, costs):
    """One slot of the square-root mKF: update on the m received rows r, then predict.

    Lower-triangularises the pre-array Z (m+K, m+2K) from the right by Householder
    reflections (an LQ factorisation, as LAPACK's QR of Zᵀ)::

        [ V_rr^½   C_r R   0  ]          [ S^½     0    0 ]
        [   0      A R    W^½ ]  Θ   =   [ A K̄    R⁺   0 ]

    then x̂(t+1) = A x̂ + B u + A K̄ S^-½ (y_r − C_r x̂), P(t+1) = R⁺ R⁺ᵀ, and the costs
    x̂(t+1)ᵀ Q x̂(t+1) and Tr(Q P(t+1)) of the next slot's prior. Z is held transposed
    (T = Zᵀ, row-major), so that applying a reflection runs along contiguous rows; the
    reflections skip the entries that the structure keeps zero (V_rr^½ and W^½ lower
    triangular), so each one spans K + 1 entries.

    Parameters
    ----------
    T : ndarray (≥ m+2K, ≥ m+K)
        Work array, overwritten.
    w : ndarray (≥ m+K,)
        Work vector, overwritten (apart from T, so that its loops vectorise).
    m, K : int
        Received rows, state dimension.
    Lv : ndarray (m, m)
        V_rr^½, lower triangular.
    C : ndarray (M, K)
    r : ndarray (≥ m,) of int64
        The received rows.
    R : ndarray (K, K)
        Factor of the prior, P = R Rᵀ.
    A : ndarray (K, K)
    Lw : ndarray (K, K)
        W^½, lower triangular.
    x_hat : ndarray (K,)
    B : ndarray (K, N)
    u : ndarray (N,)
        u_rx of the slot.
    y : ndarray (M,)
        Measurements; only the rows r are read.
    Q : ndarray (K, K)
    x_out : ndarray (K,)
    R_out, P_out : ndarray (K, K)
        R⁺ (lower triangular; its diagonal may take either sign) and P(t+1).
    costs : ndarray (2,)
        x̂ᵀQx̂ and Tr(QP) of the slot's result.

    Returns
    -------
    status : int
        :data:`OK`; :data:`BOUND` when x̂ or P is past a bound of the filter (x_out and
        R_out hold the unbounded result, P_out and costs are not written); :data:`REDO`
        when the arithmetic overflowed or S^½ is singular (nothing usable written).
    """
    n = m + K
    W = m + 2 * K
    for j in range(W):
        for i in range(n):
            T[j, i] = 0.0
    # T[:m, :m] = V_rr^½ᵀ; T[m:m+K, :m] = (C_r R)ᵀ
    for i in range(m):
        for j in range(i + 1):
            T[j, i] = Lv[i, j]
        ri = r[i]
        for j in range(K):
            w[j] = 0.0
        for k in range(K):
            c = C[ri, k]
            for j in range(K):
                w[j] += c * R[k, j]
        for j in range(K):
            T[m + j, i] = w[j]
    # T[m:m+K, m:] = (A R)ᵀ; T[m+K:, m:] = W^½ᵀ
    for i in range(K):
        for j in range(K):
            w[j] = 0.0
        for k in range(K):
            a = A[i, k]
            for j in range(K):
                w[j] += a * R[k, j]
        for j in range(K):
            T[m + j, m + i] = w[j]
        for j in range(i + 1):
            T[m + K + j, m + i] = Lw[i, j]
    # Householder reflections from the right, one row of Z (a column of T) each. Row i < m
    # spans column i and columns m..m+K−1; row m+k spans columns m+k..m+K+k (contiguous).
    for i in range(n):
        if i < m:
            lo, hi = m, m + K  # the span beyond column i
        else:
            lo, hi = i + 1, m + K + (i - m) + 1
        alpha = T[i, i]
        amax = 0.0
        for j in range(lo, hi):
            a = abs(T[j, i])
            if a > amax:
                amax = a
        if amax == 0.0:
            continue  # nothing to zero: the reflection is the identity
        a0 = abs(alpha)
        if a0 > amax:
            amax = a0
        ss = 0.0
        for j in range(lo, hi):
            t = T[j, i] / amax
            ss += t * t
        t = alpha / amax
        norm = amax * math.sqrt(t * t + ss)
        beta = -norm if alpha >= 0.0 else norm
        tau = (beta - alpha) / beta
        scale = 1.0 / (alpha - beta)
        for j in range(lo, hi):
            T[j, i] *= scale  # the reflector v (v_i = 1)
        # rows k > i of Z: s_k = τ (Z[k, i] + Σ_j Z[k, j] v_j); Z[k, ·] −= s_k v
        for k in range(i + 1, n):
            w[k] = T[i, k]
        for j in range(lo, hi):
            vj = T[j, i]
            for k in range(i + 1, n):
                w[k] += T[j, k] * vj
        for k in range(i + 1, n):
            w[k] *= tau
            T[i, k] -= w[k]
        for j in range(lo, hi):
            vj = T[j, i]
            for k in range(i + 1, n):
                T[j, k] -= w[k] * vj
        T[i, i] = beta
        for j in range(lo, hi):
            T[j, i] = 0.0
    # x̂(t+1) = A x̂ + B u + A K̄ z,  S^½ z = y_r − C_r x̂  (forward substitution; Z = Tᵀ)
    N = u.shape[0]
    for i in range(K):
        s = 0.0
        for k in range(K):
            s += A[i, k] * x_hat[k]
        for k in range(N):
            s += B[i, k] * u[k]
        x_out[i] = s
    for i in range(m):
        ri = r[i]
        e = y[ri]
        for k in range(K):
            e -= C[ri, k] * x_hat[k]
        for k in range(i):
            e -= T[k, i] * w[k]
        d = T[i, i]
        if d == 0.0:
            return REDO
        w[i] = e / d
    for k in range(m):
        zk = w[k]
        for i in range(K):
            x_out[i] += T[k, m + i] * zk
    xx = 0.0
    for i in range(K):
        xx += x_out[i] * x_out[i]
    rr = 0.0
    for i in range(K):
        for j in range(K):
            v = T[m + j, m + i] if j <= i else 0.0
            R_out[i, j] = v
            rr += v * v
    if not (xx <= _X2_MAX and rr <= P_MAX):  # Tr(P) bounds its eigenvalues; NaN fails
        return BOUND if (xx < _FAR and rr < _FAR) else REDO
    cov_costs(R_out, x_out, Q, P_out, costs)
    return OK


def cov_costs(R, x, Q, P, costs):
    """P = R Rᵀ (exactly symmetric) and the costs x̂ᵀQx̂, Tr(QP) into ``P`` and ``costs``.

    R, Q, P : ndarray (K, K); x : ndarray (K,); costs : ndarray (2,).
    """
    K = x.shape[0]
    for i in range(K):
        for j in range(i + 1):
            s = 0.0
            for k in range(K):
                s += R[i, k] * R[j, k]
            P[i, j] = s
            P[j, i] = s
    sx = 0.0
    sp = 0.0
    for i in range(K):
        qx = 0.0
        for j in range(K):
            qx += Q[i, j] * x[j]
            sp += Q[i, j] * P[j, i]
        sx += x[i] * qx
    costs[0] = sx
    costs[1] = sp


# ---------------------------------------------------------------------------- the radio


def _ndtr(a):
    """Φ(a), the standard normal distribution function (as scipy's ``ndtr``)."""
    x = a * _SQRT1_2
    z = abs(x)
    if z < _SQRT1_2:
        return 0.5 + 0.5 * math.erf(x)
    y = 0.5 * math.erfc(z)
    return 1.0 - y if x > 0.0 else y


def success(G, snr_per_gain, rate, blocklength, out):
    """κ(G) = 1 − ε(γ) for every pair: Φ((log2(1+γ) − b/l) / sqrt(V(γ)/l)), γ = g·P/σ².

    G, out : ndarray (D, L) (γ = 0 gives 0); snr_per_gain = P_max/σ² (linear);
    rate = b/l; blocklength = l.
    """
    D, L = G.shape
    for d in range(D):
        for l in range(L):
            g = G[d, l] * snr_per_gain
            if not g > 0.0:
                out[d, l] = 0.0
                continue
            # V(γ) = (1 − (1+γ)⁻²)(log2 e)²
            q = 1.0 + g
            dispersion = (1.0 - 1.0 / (q * q)) * (_LOG2E * _LOG2E)
            z = (math.log2(q) - rate) / math.sqrt(dispersion / blocklength)
            out[d, l] = _ndtr(z)


# ---------------------------------------------------------------------------- control


def subset_gain(Gm, H, x_hat, mask, work, u):
    """u_S = −(G_SS)⁻¹ H_S x̂ over the scheduled actuators S, 0 elsewhere.

    G_SS = R_SS + β B_Sᵀ S B_S is symmetric positive definite: a Cholesky solve in
    ``work``.

    Parameters
    ----------
    Gm : ndarray (N, N)
    H : ndarray (N, K)
        β Bᵀ S A.
    x_hat : ndarray (K,)
    mask : ndarray (N,) of bool
    work : ndarray (≥ N, ≥ N+1)
    u : ndarray (N,)

    Returns
    -------
    ok : bool
        False when G_SS is not numerically positive definite (u not written).
    """
    N, K = H.shape
    n = 0
    for a in range(N):
        if mask[a]:
            n += 1
    # work[:n, :n] = G_SS, work[:n, n] = H_S x̂
    i = 0
    for a in range(N):
        if not mask[a]:
            continue
        j = 0
        for b in range(N):
            if mask[b]:
                work[i, j] = Gm[a, b]
                j += 1
        s = 0.0
        for k in range(K):
            s += H[a, k] * x_hat[k]
        work[i, n] = s
        i += 1
    # G_SS = L Lᵀ (L in the lower triangle of work)
    for j in range(n):
        s = work[j, j]
        for k in range(j):
            s -= work[j, k] * work[j, k]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        work[j, j] = d
        for i in range(j + 1, n):
            s = work[i, j]
            for k in range(j):
                s -= work[i, k] * work[j, k]
            work[i, j] = s / d
    # L z = rhs, then Lᵀ v = z (in place in column n)
    for i in range(n):
        s = work[i, n]
        for k in range(i):
            s -= work[i, k] * work[k, n]
        work[i, n] = s / work[i, i]
    for i in range(n - 1, -1, -1):
        s = work[i, n]
        for k in range(i + 1, n):
            s -= work[k, i] * work[k, n]
        work[i, n] = s / work[i, i]
    i = 0
    for a in range(N):
        if mask[a]:
            u[a] = -work[i, n]
            i += 1
        else:
            u[a] = 0.0
    return True


# ---------------------------------------------------------------------------- matching


def max_matching(w, transpose, nr, nc, u, v, spc, path, col4row, row4col, sr, sc, remaining):
    """Maximum-weight assignment of the (nr, nc) problem, nr ≤ nc: ``col4row[i]`` the
    column of row i. The problem's weight of (i, j) is ``w[i, j]``, or ``w[j, i]`` when
    ``transpose`` (w then (nc, nr)).

    The shortest augmenting path method (Jonker–Volgenant as Crouse formulates it for
    rectangular problems) on the costs −w, one row at a time, with the same order of
    operations and tie-breaking as scipy's ``linear_sum_assignment`` (its C++ solver), so
    that where several assignments are optimal both pick the same one.

    u (nr,), v, spc, path, row4col (nc,), col4row (nr,), sr (nr,) and sc (nc,) bool,
    remaining (nc,): work arrays, overwritten. Returns False where a weight is not finite
    (nothing usable written).
    """
    inf = math.inf
    for i in range(nr):
        u[i] = 0.0
        col4row[i] = -1
        for j in range(nc):
            x = w[j, i] if transpose else w[i, j]
            if not (x - x == 0.0):  # NaN or ±inf
                return False
    for j in range(nc):
        v[j] = 0.0
        path[j] = -1
        row4col[j] = -1
    for cur in range(nr):
        # augmenting_path: Dijkstra from row ``cur`` over the reduced costs
        min_val = 0.0
        num = nc
        for it in range(nc):
            remaining[it] = nc - it - 1
        for i in range(nr):
            sr[i] = False
        for j in range(nc):
            sc[j] = False
            spc[j] = inf
        i = cur
        sink = -1
        while sink == -1:
            index = -1
            lowest = inf
            sr[i] = True
            for it in range(num):
                j = remaining[it]
                c = -(w[j, i] if transpose else w[i, j])
                r = min_val + c - u[i] - v[j]
                if r < spc[j]:
                    path[j] = i
                    spc[j] = r
                if spc[j] < lowest or (spc[j] == lowest and row4col[j] == -1):
                    lowest = spc[j]
                    index = it
            min_val = lowest
            if min_val == inf or index < 0:
                return False
            j = remaining[index]
            if row4col[j] == -1:
                sink = j
            else:
                i = row4col[j]
            sc[j] = True
            num -= 1
            remaining[index] = remaining[num]
        # the dual variables, then the augmentation along the path
        u[cur] += min_val
        for i in range(nr):
            if sr[i] and i != cur:
                u[i] += min_val - spc[col4row[i]]
        for j in range(nc):
            if sc[j]:
                v[j] -= min_val - spc[j]
        j = sink
        while True:
            i = path[j]
            row4col[j] = i
            k = col4row[i]
            col4row[i] = j
            j = k
            if i == cur:
                break
    return True


def assign(w, drop_below, work, iwork, bwork, D, ch):
    """MBGM of one plant (:func:`wncs.matching.assign`): the maximum-weight assignment of
    devices (rows of w, (Dn, L)) to channels, pairs of weight ≤ ``drop_below`` dropped,
    into ``D`` (Dn, L) bool (written whole) and ``ch`` (Dn,) int64 (the channel of each
    device, −1 none).

    work (≥ 4·max(Dn, L),) float64, iwork (≥ 4·max(Dn, L),) int64, bwork (≥ 2·max(Dn, L),)
    bool: work arrays. Returns False where a weight is not finite (D and ch not written).
    """
    Dn, L = w.shape
    transpose = L < Dn
    nr, nc = (L, Dn) if transpose else (Dn, L)
    u, v, spc = work[:nr], work[nr:nr + nc], work[nr + nc:nr + 2 * nc]
    path, row4col = iwork[:nc], iwork[nc:2 * nc]
    col4row, remaining = iwork[2 * nc:2 * nc + nr], iwork[2 * nc + nr:3 * nc + nr]
    sr, sc = bwork[:nr], bwork[nr:nr + nc]
    if not max_matching(w, transpose, nr, nc, u, v, spc, path, col4row, row4col, sr, sc,
                        remaining):
        return False
    for d in range(Dn):
        ch[d] = -1
        for l in range(L):
            D[d, l] = False
    for i in range(nr):
        j = col4row[i]
        d, l = (j, i) if transpose else (i, j)
        if w[d, l] > drop_below:
            D[d, l] = True
            ch[d] = l
    return True


def gca_match(G, snr_per_gain, rate, blocklength, a_com, a_ctrl, M, drop_below, work,
              iwork, bwork, W, D, ch, u):
    """What follows the GCA actor in one plant's slot: κ(G) (:func:`success`), the weights
    a_com ⊙ κ(G) into ``W``, MBGM (:func:`assign`, pairs ≤ ``drop_below`` dropped) into
    ``D`` and ``ch``, and the commands ``u`` (N,): a_ctrl for the actuators (rows M..) that
    got a channel, 0 for the others.

    Returns 0; 1 where a weight is not finite; 2 where a command is not finite.
    """
    success(G, snr_per_gain, rate, blocklength, W)
    Dn, L = W.shape
    for d in range(Dn):
        for l in range(L):
            W[d, l] = a_com[d, l] * W[d, l]
    if not assign(W, drop_below, work, iwork, bwork, D, ch):
        return 1
    N = u.shape[0]
    bad = False
    for n in range(N):
        x = a_ctrl[n] if ch[M + n] >= 0 else 0.0
        u[n] = x
        if not (x - x == 0.0):
            bad = True
    return 2 if bad else 0


# ---------------------------------------------------------------------------- compilation

_f8_1, _f8_2 = "float64[::1]", "float64[:, ::1]"
#: Each kernel's one signature (C-contiguous float64 arrays, int64 indices and scalars),
#: callees before their callers.
SIGNATURES = {
    "_ndtr": "float64(float64)",
    "cov_costs": f"void({_f8_2}, {_f8_1}, {_f8_2}, {_f8_2}, {_f8_1})",
    "sqrt_slot": f"int64({_f8_2}, {_f8_1}, int64, int64, {_f8_2}, {_f8_2}, int64[::1], {_f8_2}, "
                 f"{_f8_2}, {_f8_2}, {_f8_1}, {_f8_2}, {_f8_1}, {_f8_1}, {_f8_2}, {_f8_1}, "
                 f"{_f8_2}, {_f8_2}, {_f8_1})",
    "success": f"void({_f8_2}, float64, float64, float64, {_f8_2})",
    "subset_gain": f"boolean({_f8_2}, {_f8_2}, {_f8_1}, boolean[::1], {_f8_2}, {_f8_1})",
    "max_matching": f"boolean({_f8_2}, boolean, int64, int64, {_f8_1}, {_f8_1}, {_f8_1}, "
                    "int64[::1], int64[::1], int64[::1], boolean[::1], boolean[::1], int64[::1])",
    "assign": f"boolean({_f8_2}, float64, {_f8_1}, int64[::1], boolean[::1], boolean[:, ::1], "
              "int64[::1])",
    "gca_match": f"int64({_f8_2}, float64, float64, float64, {_f8_2}, {_f8_1}, int64, float64, "
                 f"{_f8_1}, int64[::1], boolean[::1], {_f8_2}, boolean[:, ::1], int64[::1], "
                 f"{_f8_1})",
}
_PLAIN = {"_ndtr": _ndtr, "sqrt_slot": sqrt_slot, "cov_costs": cov_costs, "success": success,
          "subset_gain": subset_gain, "max_matching": max_matching, "assign": assign,
          "gca_match": gca_match}


class Compiled:
    """The compiled kernels (attributes named as the functions above) and how they came."""

    def __init__(self, funcs: dict, source: str, reason: str | None):
        self.__dict__.update(funcs)
        self.source = source  # "cache": loaded from the cache directory; "compiled"
        self.reason = reason  # why the cache was not used, when it was not


_STATE: dict = {"compiled": None, "tried": False, "reason": "not warmed"}


def compiled() -> Compiled | None:
    """The compiled kernels once :func:`warm` succeeded, else None (use the references)."""
    return _STATE["compiled"]


def warmed() -> bool:
    """Whether :func:`warm` (or :func:`disable`) has run in this process."""
    return _STATE["tried"]


def status() -> dict:
    """``{"kernels": "numba" | "numpy", "source": …, "reason": …}`` for logs and metrics."""
    c = _STATE["compiled"]
    if c is None:
        return {"kernels": "numpy", "source": None, "reason": _STATE["reason"]}
    return {"kernels": "numba", "source": c.source, "reason": c.reason}


def disable(reason: str = "disabled") -> None:
    """Run the numpy references from now on (tests; an operator's choice)."""
    _STATE.update(compiled=None, tried=True, reason=reason)


def warm(cache_dir: str | os.PathLike | None = None, enabled: bool = True) -> Compiled | None:
    """Compile every kernel once per process: from ``cache_dir`` when it holds a fresh
    cache for this machine, else in memory (and written there when it is writable).

    Never raises: numba missing or failing leaves :func:`compiled` None. Call it at start,
    before the service says it is ready; later calls return what the first one did.
    """
    if _STATE["tried"]:
        return _STATE["compiled"]
    _STATE["tried"] = True
    if not enabled:
        _STATE["reason"] = "disabled"
        return None
    try:
        import numba  # noqa: F401  (the dependency may be missing or broken)
    except Exception as e:  # noqa: BLE001
        _STATE["reason"] = f"numba cannot be imported ({type(e).__name__}: {e})"
        return None
    reason = None
    funcs = None
    if cache_dir is not None:
        try:
            funcs, loaded = _compile(os.fspath(cache_dir))
            source = "cache" if loaded else "compiled"
            if not loaded:
                reason = f"no fresh cache for this machine in {os.fspath(cache_dir)}"
        except Exception as e:  # noqa: BLE001  an unusable cache: compile in memory
            reason = f"cache {os.fspath(cache_dir)} not used ({type(e).__name__}: {e})"
            funcs = None
    if funcs is None:
        try:
            funcs, _ = _compile(None)
            source = "compiled"
        except Exception as e:  # noqa: BLE001
            _STATE["reason"] = f"numba failed to compile ({type(e).__name__}: {e})"
            return None
    _STATE["compiled"] = Compiled(funcs, source, reason)
    _STATE["reason"] = reason
    return _STATE["compiled"]


def _compile(cache_dir: str | None):
    """numba dispatchers of every kernel, each compiled for its signature, and whether
    all came from the cache. With ``cache_dir``: read from it, written when writable.

    A kernel that calls another (:func:`sqrt_slot` → :func:`cov_costs`) is compiled from
    a copy of its function whose globals name the compiled callee."""
    import types

    import numba

    funcs, loaded = {}, cache_dir is not None
    env = dict(globals())
    for name, sig in SIGNATURES.items():
        plain = _PLAIN[name]
        py = types.FunctionType(plain.__code__, env, plain.__name__, plain.__defaults__)
        py.__qualname__ = plain.__qualname__
        d = numba.njit(nogil=True, error_model="numpy")(py)
        if cache_dir is not None:
            d._cache = _cache_for(py, cache_dir)
        d.compile(sig)
        loaded &= sum(d.stats.cache_hits.values()) > 0
        d.disable_compile()  # a call with other types raises instead of compiling
        funcs[name] = env[name] = d
    _first_calls(funcs)
    return funcs, loaded


def _first_calls(funcs: dict) -> None:
    """Call each kernel once on small inputs: what the first call of a compiled or loaded
    function does once (finalising its code, the dispatcher's type caches) happens here,
    not in a plant's first slot."""
    import numpy as np

    K, M, N, m = 2, 2, 1, 1
    e = np.eye(K)
    funcs["sqrt_slot"](np.zeros((M + 2 * K, M + K)), np.zeros(M + K), m, K, np.eye(m),
                       np.ones((M, K)), np.zeros(M, dtype=np.int64), e, e, e, np.zeros(K),
                       np.ones((K, N)), np.zeros(N), np.zeros(M), e, np.empty(K),
                       np.empty((K, K)), np.empty((K, K)), np.empty(2))
    funcs["cov_costs"](e, np.zeros(K), e, np.empty((K, K)), np.empty(2))
    funcs["success"](np.full((2, 2), 1e-7), 1e8, 2.0, 200.0, np.empty((2, 2)))
    funcs["subset_gain"](e, e, np.ones(K), np.ones(K, dtype=bool), np.empty((K, K + 1)),
                         np.empty(K))
    funcs["_ndtr"](0.0)
    w = np.array([[0.5, 0.2], [0.1, 0.9], [0.3, 0.3]])
    ws, iw, bw = np.empty(12), np.empty(12, dtype=np.int64), np.empty(6, dtype=bool)
    D, ch = np.empty((3, 2), dtype=bool), np.empty(3, dtype=np.int64)
    funcs["assign"](w, 1e-6, ws, iw, bw, D, ch)
    funcs["assign"](np.ascontiguousarray(w.T), 1e-6, ws, iw, bw, np.empty((2, 3), dtype=bool),
                    np.empty(2, dtype=np.int64))
    funcs["gca_match"](np.full((3, 2), 1e-7), 1e8, 2.0, 200.0, w, np.ones(1), 2, 1e-6, ws, iw,
                       bw, np.empty((3, 2)), D, ch, np.empty(1))


def _cache_for(py_func, cache_dir: str):
    """A numba FunctionCache in ``cache_dir`` that also reads a read-only directory
    (numba's own locators refuse one); where it cannot be written the kernel compiled
    in memory is not saved."""
    from numba.core import caching

    class Locator(caching._SourceFileBackedLocatorMixin, caching._CacheLocator):
        def __init__(self, py_func, py_file):
            self._py_file = py_file
            self._lineno = py_func.__code__.co_firstlineno
            self._cache_path = os.path.join(cache_dir,
                                            self.get_suitable_cache_subpath(py_file))

        def ensure_cache_path(self):
            if not os.path.isdir(self._cache_path):
                os.makedirs(self._cache_path, exist_ok=True)

        def get_cache_path(self):
            return self._cache_path

        @classmethod
        def from_function(cls, py_func, py_file):
            return cls(py_func, py_file)

    class Impl(caching.CompileResultCacheImpl):
        _locator_classes = [Locator]

    class Cache(caching.FunctionCache):
        _impl_class = Impl

        def save_overload(self, sig, data):
            try:
                super().save_overload(sig, data)
            except OSError:  # read-only or full: the kernel runs from memory
                pass

    return Cache(py_func)
