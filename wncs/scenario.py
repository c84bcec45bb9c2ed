"""Scenario: the plant, the cost weights and the radio of one coupled multi-loop system.

A scenario is the contract between training, the simulator and the service.
This module generates seeded scenarios (SPEC §2), validates them field by
field, and converts to and from the JSON object of the scenario file. The
functions that read or write files take or return plain dicts and strings; no
file I/O happens here except in :func:`load` and :func:`save`, which are thin.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .channel import birth_death_matrix, cumulative, stationary, success_table

VERSION = 1
DEFAULT_GAINS = [10.0**e for e in range(-10, 0)]


class ScenarioError(ValueError):
    """A scenario that is not valid; ``field`` names the field at fault."""

    def __init__(self, field_name: str, message: str):
        self.field = field_name
        super().__init__(f"scenario field '{field_name}': {message}")


@dataclass(frozen=True, eq=False)
class Scenario:
    """One system: sizes, plant matrices, cost weights and the channel chains.

    Attributes
    ----------
    K, M, N, L : int
        State dimension, sensors, actuators, channels.
    A : ndarray (K, K)
    B : ndarray (K, N)
    C : ndarray (M, K)
    W : ndarray (K, K)
        Process noise covariance.
    V : ndarray (M, M)
        Measurement noise covariance.
    Q : ndarray (K, K)
    R : ndarray (N, N)
    gains : ndarray (H,)
        Channel power gain of each state, ascending.
    transitions : ndarray (M+N, L, H, H)
        ``[d][l][h][h']`` = Pr(next state h' | now h) for device d on channel l.
    """

    name: str
    seed: int | None
    recipe: dict
    K: int
    M: int
    N: int
    L: int
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    W: np.ndarray
    V: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    gains: np.ndarray
    transitions: np.ndarray
    p_max_dbm: float = 23.0
    noise_dbm: float = -60.0
    rate: float = 2.0
    blocklength: int = 200
    x_max: float = 100.0
    beta: float = 0.99
    slot_ms: float = 10.0
    version: int = VERSION
    # derived tables, made once per object (dataclasses.replace starts a new one)
    _derived: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def D(self) -> int:
        """Number of devices, M + N (sensors first)."""
        return self.M + self.N

    @property
    def H(self) -> int:
        return len(self.gains)

    @property
    def success(self) -> np.ndarray:
        """Packet success probability of each gain state, shape (H,)."""
        if "success" not in self._derived:
            self._derived["success"] = success_table(
                self.gains, self.p_max_dbm, self.noise_dbm, self.rate, self.blocklength
            )
        return self._derived["success"]

    @property
    def cum_transitions(self) -> np.ndarray:
        """Cumulative transition rows, shape (M+N, L, H, H)."""
        if "cum" not in self._derived:
            self._derived["cum"] = cumulative(self.transitions)
        return self._derived["cum"]

    @property
    def cum_stationary(self) -> np.ndarray:
        """Cumulative stationary law of each chain, shape (M+N, L, H)."""
        if "cum_pi" not in self._derived:
            self._derived["cum_pi"] = cumulative(stationary(self.transitions))
        return self._derived["cum_pi"]

    def to_dict(self) -> dict:
        def mat(a):
            return np.asarray(a, dtype=float).tolist()

        return {
            "version": self.version,
            "name": self.name,
            "seed": self.seed,
            "recipe": self.recipe,
            "K": self.K,
            "M": self.M,
            "N": self.N,
            "L": self.L,
            "A": mat(self.A),
            "B": mat(self.B),
            "C": mat(self.C),
            "W": mat(self.W),
            "V": mat(self.V),
            "Q": mat(self.Q),
            "R": mat(self.R),
            "gains": mat(self.gains),
            "transitions": mat(self.transitions),
            "p_max_dbm": self.p_max_dbm,
            "noise_dbm": self.noise_dbm,
            "rate": self.rate,
            "blocklength": self.blocklength,
            "x_max": self.x_max,
            "beta": self.beta,
            "slot_ms": self.slot_ms,
        }

    def content_hash(self) -> str:
        """SHA-256 of the canonical JSON of every field but ``name`` and ``recipe``
        (computed once, like the other derived tables: a scenario is not changed in place)."""
        if "hash" not in self._derived:
            d = self.to_dict()
            d.pop("name")
            d.pop("recipe")
            blob = json.dumps(d, sort_keys=True, separators=(",", ":")).encode()
            self._derived["hash"] = hashlib.sha256(blob).hexdigest()
        return self._derived["hash"]


# --------------------------------------------------------------------------- validation

_REQUIRED = [
    "version", "name", "K", "M", "N", "L", "A", "B", "C", "W", "V", "Q", "R",
    "gains", "transitions", "p_max_dbm", "noise_dbm", "rate", "blocklength",
    "x_max", "beta", "slot_ms",
]
_OPTIONAL = ["seed", "recipe"]


def _int(d, key, lo=1):
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise ScenarioError(key, f"must be an integer >= {lo}, got {v!r}")
    return v


def _num(d, key, lo=None, hi=None, strict_lo=False):
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v):
        raise ScenarioError(key, f"must be a finite number, got {v!r}")
    if lo is not None and (v <= lo if strict_lo else v < lo):
        raise ScenarioError(key, f"must be {'>' if strict_lo else '>='} {lo}, got {v!r}")
    if hi is not None and v > hi:
        raise ScenarioError(key, f"must be <= {hi}, got {v!r}")
    return float(v)


def _array(d, key, shape, what):
    try:
        a = np.asarray(d[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise ScenarioError(key, f"must be a numeric array of shape {shape} ({what})") from None
    if a.shape != shape:
        raise ScenarioError(key, f"has shape {a.shape}, expected {shape} ({what})")
    if not np.all(np.isfinite(a)):
        raise ScenarioError(key, "contains a non-finite number (NaN or inf)")
    return a


def _psd(a, key, strict):
    if not np.allclose(a, a.T, atol=1e-9):
        raise ScenarioError(key, "must be symmetric")
    ev = np.linalg.eigvalsh(a)
    if (strict and ev.min() <= 0) or ev.min() < -1e-9:
        kind = "positive definite" if strict else "positive semi-definite"
        raise ScenarioError(key, f"must be {kind} (smallest eigenvalue {ev.min():.3g})")


def from_dict(d: dict) -> Scenario:
    """Validate a scenario object and build a :class:`Scenario`.

    Raises
    ------
    ScenarioError
        Naming the first field at fault.
    """
    if not isinstance(d, dict):
        raise ScenarioError("<root>", "a scenario must be a JSON object")
    for key in _REQUIRED:
        if key not in d:
            raise ScenarioError(key, "is missing")
    unknown = sorted(set(d) - set(_REQUIRED) - set(_OPTIONAL))
    if unknown:
        raise ScenarioError(unknown[0], "is not a scenario field")
    if d["version"] != VERSION:
        raise ScenarioError("version", f"unsupported version {d['version']!r}, expected {VERSION}")
    if not isinstance(d["name"], str) or not d["name"]:
        raise ScenarioError("name", "must be a non-empty string")
    K, M, N, L = (_int(d, k) for k in ("K", "M", "N", "L"))
    D = M + N
    if L > D:
        raise ScenarioError("L", f"{L} channels exceed the M+N = {D} devices")
    A = _array(d, "A", (K, K), "K×K")
    B = _array(d, "B", (K, N), "K×N")
    C = _array(d, "C", (M, K), "M×K")
    W = _array(d, "W", (K, K), "K×K")
    V = _array(d, "V", (M, M), "M×M")
    Q = _array(d, "Q", (K, K), "K×K")
    R = _array(d, "R", (N, N), "N×N")
    _psd(W, "W", strict=False)
    _psd(V, "V", strict=True)
    _psd(Q, "Q", strict=False)
    _psd(R, "R", strict=True)
    try:
        gains = np.asarray(d["gains"], dtype=np.float64)
    except (TypeError, ValueError):
        raise ScenarioError("gains", "must be a list of numbers") from None
    if gains.ndim != 1 or gains.size < 2:
        raise ScenarioError("gains", f"must be a list of at least 2 gains, got shape {gains.shape}")
    if not np.all(np.isfinite(gains)) or np.any(gains <= 0):
        raise ScenarioError("gains", "must be finite and > 0")
    if np.any(np.diff(gains) <= 0):
        raise ScenarioError("gains", "must be strictly ascending")
    H = gains.size
    T = _array(d, "transitions", (D, L, H, H), "(M+N)×L×H×H")
    if np.any(T < 0):
        raise ScenarioError("transitions", "has a negative probability")
    row = T.sum(axis=-1)
    bad = np.argwhere(np.abs(row - 1.0) > 1e-9)
    if bad.size:
        i = tuple(int(v) for v in bad[0])
        raise ScenarioError(
            "transitions",
            f"row [{i[0]}][{i[1]}][{i[2]}] sums to {row[i]:.12g}, not 1 (not stochastic)",
        )
    recipe = d.get("recipe", {}) or {}
    if not isinstance(recipe, dict):
        raise ScenarioError("recipe", "must be an object")
    eig = recipe.get("eig_range")
    if eig is not None:
        try:
            lo, hi = float(eig[0]), float(eig[1])
        except (TypeError, ValueError, IndexError):
            raise ScenarioError("recipe", "eig_range must be [lo, hi]") from None
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
            raise ScenarioError("recipe", f"eig_range must be finite with lo < hi, got {eig!r}")
        # The recipe draws real eigenvalues in (lo, hi): a complex or negative
        # eigenvalue is outside the declared range even if its modulus is inside.
        ev = np.linalg.eigvals(A)
        if np.any(np.abs(ev.imag) > 1e-8):
            raise ScenarioError(
                "A", f"has complex eigenvalues, outside the declared real range ({lo}, {hi})"
            )
        lam = ev.real
        if lam.min() <= lo or lam.max() >= hi:
            raise ScenarioError(
                "A",
                f"eigenvalues span [{lam.min():.6g}, {lam.max():.6g}], outside the "
                f"declared range ({lo}, {hi})",
            )
    seed = d.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise ScenarioError("seed", "must be an integer or null")
    return Scenario(
        name=d["name"], seed=seed, recipe=recipe, K=K, M=M, N=N, L=L,
        A=A, B=B, C=C, W=W, V=V, Q=Q, R=R, gains=gains, transitions=T,
        p_max_dbm=_num(d, "p_max_dbm"), noise_dbm=_num(d, "noise_dbm"),
        rate=_num(d, "rate", lo=0, strict_lo=True),
        blocklength=_int(d, "blocklength"),
        x_max=_num(d, "x_max", lo=0, strict_lo=True),
        beta=_num(d, "beta", lo=0, hi=1, strict_lo=True),
        slot_ms=_num(d, "slot_ms", lo=0, strict_lo=True),
        version=VERSION,
    )


def load(path) -> Scenario:
    """Read and validate a scenario file (JSON)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ScenarioError("<file>", f"cannot read {path}: {e.strerror}") from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise ScenarioError(
            "<file>", f"{path} is not valid JSON ({e.msg}, line {e.lineno})"
        ) from None
    return from_dict(d)


def save(scenario: Scenario, path) -> None:
    """Write a scenario file; floats are written with repr so they read back exactly."""
    Path(path).write_text(json.dumps(scenario.to_dict(), indent=1) + "\n")


# --------------------------------------------------------------------------- generation

#: ``method=None`` draws T by rejection (the historical draw, the shipped files) up to this
#: K, the largest shipped one (cond(T) ≤ 10 accepts about one Gaussian T in 10⁴ there and
#: fewer than one in 10⁵ at K = 25), and as an orthogonal matrix times a bounded scaling
#: beyond.
REJECTION_MAX_K = 20
#: The rejection draw gives up after this many T draws.
REJECTION_MAX_T_DRAWS = 1_000_000
#: The orthogonal draw gives up after this many (A, B, C) draws; each is controllable and
#: observable with probability 1, so a redraw only follows a numerically degenerate B or C.
MAX_DRAWS = 20
#: Rank tolerance of the controllability test, relative to max(1, ‖[A B]‖₂).
RANK_TOL = 1e-10
METHODS = ("rejection", "orthogonal")


def _controllable(A, B):
    """Kalman rank test, as the rejection draw has always used it."""
    K = A.shape[0]
    blocks = [B]
    for _ in range(K - 1):
        blocks.append(A @ blocks[-1])
    return np.linalg.matrix_rank(np.hstack(blocks)) == K


def uncontrollable_part(A, B, tol: float = RANK_TOL) -> np.ndarray:
    """The uncontrollable part of (A, B): an (n, n) matrix whose eigenvalues are the modes
    of A that B cannot reach; n = 0 when (A, B) is controllable.

    Controllability staircase (orthogonal reduction to block-Hessenberg form): B's range
    is rotated onto the first coordinates, the coupling of the rest to them is the next
    input, and so on until the input block is (numerically) zero or the states run out.
    Orthogonal steps keep it backward stable for large K and clustered or repeated
    eigenvalues, where the Kalman matrix [B, AB, …, A^{K−1}B] loses rank numerically.
    A singular value counts when it exceeds ``tol`` · max(1, ‖[A B]‖₂). For
    observability of (A, C) pass (Aᵀ, Cᵀ).
    """
    A = np.asarray(A, dtype=np.float64)
    Bk = np.asarray(B, dtype=np.float64)
    thresh = tol * max(1.0, float(np.linalg.norm(np.hstack([A, Bk]), 2)))
    Ak = A
    while Ak.shape[0] > 0:
        U, sv, _ = np.linalg.svd(Bk, full_matrices=True)
        r = int(np.sum(sv > thresh))
        if r == 0:
            break
        At = U.T @ Ak @ U
        Ak, Bk = At[r:, r:], At[r:, :r]
    return Ak


def controllable(A, B, tol: float = RANK_TOL) -> bool:
    """(A, B) controllable (:func:`uncontrollable_part` is empty)."""
    return uncontrollable_part(A, B, tol).shape[0] == 0


def _haar(rng, K):
    """A random orthogonal K×K matrix, uniform (Haar) on O(K)."""
    Qm, Rm = np.linalg.qr(rng.standard_normal((K, K)))
    return Qm * np.where(np.diag(Rm) < 0, -1.0, 1.0)


def _plant_rejection(rng, K, M, N, lo, hi, max_cond):
    """The historical draw: T standard normal redrawn until cond(T) ≤ max_cond."""
    draws = 0
    t_draws = 0
    while True:
        draws += 1
        lam = rng.uniform(lo, hi, size=K)
        while True:
            t_draws += 1
            if t_draws > REJECTION_MAX_T_DRAWS:
                raise ValueError(
                    f"no T with cond(T) <= {max_cond} in {REJECTION_MAX_T_DRAWS} draws at "
                    f"K = {K}: use method='orthogonal' (the default beyond K = "
                    f"{REJECTION_MAX_K})")
            T = rng.standard_normal((K, K))
            if np.linalg.cond(T) <= max_cond:
                break
        A = T @ np.diag(lam) @ np.linalg.inv(T)
        B = rng.standard_normal((K, N))
        C = rng.standard_normal((M, K))
        if _controllable(A, B) and _controllable(A.T, C.T):
            return A, B, C, draws


def _plant_orthogonal(rng, K, M, N, lo, hi, max_cond, max_draws):
    """T = U diag(s) Vᵀ, U and V Haar-orthogonal, s log-uniform in [1, max_cond]: the
    condition number of T is max(s)/min(s) ≤ max_cond by construction and T⁻¹ is exact."""
    for draws in range(1, max_draws + 1):
        lam = rng.uniform(lo, hi, size=K)
        U, Vt = _haar(rng, K), _haar(rng, K).T
        s = np.exp(rng.uniform(0.0, np.log(max_cond), size=K))
        T = (U * s) @ Vt
        T_inv = (Vt.T / s) @ U.T
        A = (T * lam) @ T_inv
        B = rng.standard_normal((K, N))
        C = rng.standard_normal((M, K))
        if controllable(A, B) and controllable(A.T, C.T):
            return A, B, C, draws
    raise ValueError(f"no controllable and observable draw in {max_draws} draws "
                     f"(K = {K}, M = {M}, N = {N})")


def _chains(rng, D, L, bad_bias, stay_lo, stay_hi):
    H = len(DEFAULT_GAINS)
    stays = rng.uniform(stay_lo, stay_hi, size=(D, L))
    trans = np.empty((D, L, H, H))
    for d in range(D):
        for l in range(L):
            trans[d, l] = birth_death_matrix(stays[d, l], bad_bias, H)
    return trans


_CHANNELS = ("birth-death chain per (device, channel); stay ~ U(stay_lo, stay_hi); "
             "a move goes down w.p. r/(1+r), up w.p. 1/(1+r), r = bad_bias; "
             "a move past either end stays put")


def generate(
    K: int,
    M: int,
    N: int,
    L: int,
    seed: int,
    *,
    bad_bias: float = 1.0,
    stay_lo: float = 0.5,
    stay_hi: float = 0.9,
    eig_range: tuple[float, float] = (1.0, 1.1),
    name: str | None = None,
    max_cond: float = 10.0,
    method: str | None = None,
    max_draws: int = MAX_DRAWS,
) -> Scenario:
    """Draw a random scenario (SPEC §2), reproducible from ``seed``.

    A = T diag(λ) T⁻¹ with λ uniform in ``eig_range`` and T a random matrix with
    condition number ≤ ``max_cond`` (dense off-diagonal coupling); B, C standard
    normal; redrawn until (A, B) is controllable and (A, C) observable. Each
    (device, channel) pair gets a birth–death chain with its stay probability
    uniform in [stay_lo, stay_hi] and down/up bias ``bad_bias``.

    ``method`` picks how T is drawn (None: ``"rejection"`` for K ≤
    :data:`REJECTION_MAX_K`, else ``"orthogonal"``):

    - ``"rejection"``: T standard normal, redrawn until cond(T) ≤ ``max_cond``
      (Kalman rank tests). The shipped files were drawn so; it stops terminating in
      practice at K of about 25.
    - ``"orthogonal"``: T = U diag(s) Vᵀ with U, V Haar-orthogonal and s log-uniform in
      [1, max_cond], so cond(T) ≤ max_cond holds by construction; staircase rank tests;
      at most ``max_draws`` (A, B, C) draws, recorded in the recipe as ``draws``.
    """
    if method is None:
        method = "rejection" if K <= REJECTION_MAX_K else "orthogonal"
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    rng = np.random.default_rng(seed)
    lo, hi = eig_range
    if method == "rejection":
        A, B, C, draws = _plant_rejection(rng, K, M, N, lo, hi, max_cond)
        recipe = {
            "A": "T diag(lambda) T^-1, lambda ~ U(eig_range), T ~ N(0,1) with cond(T) <= "
                 "max_cond",
        }
    else:
        A, B, C, draws = _plant_orthogonal(rng, K, M, N, lo, hi, max_cond, max_draws)
        recipe = {
            "A": "T diag(lambda) T^-1, lambda ~ U(eig_range), T = U diag(s) V^T with U, V "
                 "Haar-orthogonal and log s ~ U(0, log max_cond), so cond(T) <= max_cond",
            "method": "orthogonal",
        }
    trans = _chains(rng, M + N, L, bad_bias, stay_lo, stay_hi)
    recipe.update({
        "B": "N(0,1)",
        "C": "N(0,1)",
        "eig_range": [lo, hi],
        "max_cond": max_cond,
        "channels": _CHANNELS,
        "bad_bias": bad_bias,
        "stay_lo": stay_lo,
        "stay_hi": stay_hi,
    })
    if method == "orthogonal":
        recipe["draws"] = draws
    eye = np.eye
    return Scenario(
        name=name or f"L{L}-N{N}-M{M}",
        seed=seed,
        recipe=recipe,
        K=K, M=M, N=N, L=L,
        A=A, B=B, C=C,
        W=eye(K), V=eye(M), Q=eye(K), R=eye(N),
        gains=np.asarray(DEFAULT_GAINS),
        transitions=trans,
    )


# --------------------------------------------------------------------------- a user's plant

PLANT_FIELDS = ("A", "B", "C", "W", "V", "Q", "R")
PLANT_REQUIRED = ("A", "B", "C", "W", "V")


def _matrix(key, value, shape, what):
    """A finite float64 matrix of the expected shape, or a ScenarioError that says which."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ScenarioError(key, f"must be a numeric matrix ({what})") from None
    if a.ndim != 2:
        raise ScenarioError(key, f"must be a matrix (2-D), got {a.ndim} dimension(s) ({what})")
    want = tuple(shape)
    if any(w is not None and g != w for g, w in zip(a.shape, want, strict=True)):
        sw = "(" + ", ".join("?" if w is None else str(w) for w in want) + ")"
        raise ScenarioError(key, f"has shape {a.shape}, expected {sw}: {what}")
    bad = np.argwhere(~np.isfinite(a))
    if bad.size:
        raise ScenarioError(key, f"contains a non-finite number (NaN or inf) at "
                                 f"[{bad[0][0]}, {bad[0][1]}]")
    return a


def _covariance(key, a, strict, what):
    if not np.allclose(a, a.T, atol=1e-9):
        raise ScenarioError(key, f"must be symmetric ({what})")
    ev = np.linalg.eigvalsh(a)
    if (strict and ev.min() <= 0) or ev.min() < -1e-9:
        kind = "positive definite" if strict else "positive semi-definite"
        raise ScenarioError(key, f"must be {kind} ({what}); its smallest eigenvalue is "
                                 f"{ev.min():.3g}")


def _mode(lam: complex) -> str:
    return f"{lam.real:.6g}" if abs(lam.imag) < 1e-12 else f"{lam.real:.6g}{lam.imag:+.6g}j"


def from_plant(
    A, B, C, W, V, *,
    L: int,
    seed: int,
    Q=None,
    R=None,
    name: str = "plant",
    bad_bias: float = 1.0,
    stay_lo: float = 0.5,
    stay_hi: float = 0.9,
) -> Scenario:
    """A scenario for a given plant (A, B, C, W, V; Q, R identity unless given) with the
    channel chains of :func:`generate` drawn from ``seed`` for L channels.

    Raises
    ------
    ScenarioError
        Naming the matrix at fault and what it should be: shape, a non-finite entry, a
        covariance that is not symmetric PSD (V, R: positive definite), (A, B) not
        controllable (field ``B``) or (A, C) not observable (field ``C``).
    """
    A = _matrix("A", A, (None, None), "the K×K state matrix")
    K = A.shape[0]
    if A.shape != (K, K) or K < 1:
        raise ScenarioError("A", f"has shape {A.shape}, expected a square K×K matrix (K states)")
    B = _matrix("B", B, (K, None), f"one row per state (K = {K} from A), one column per "
                                   "actuator")
    C = _matrix("C", C, (None, K), f"one row per sensor, one column per state (K = {K} from "
                                   "A)")
    N, M = B.shape[1], C.shape[0]
    if N < 1:
        raise ScenarioError("B", "has no column: the plant needs at least one actuator")
    if M < 1:
        raise ScenarioError("C", "has no row: the plant needs at least one sensor")
    given = ", Q, R" if Q is not None and R is not None else (
        ", Q" if Q is not None else ", R" if R is not None else "")
    W = _matrix("W", W, (K, K), f"process noise covariance, K×K = {K}×{K}")
    V = _matrix("V", V, (M, M), f"measurement noise covariance, M×M = {M}×{M}")
    Q = np.eye(K) if Q is None else _matrix("Q", Q, (K, K), f"state cost, K×K = {K}×{K}")
    R = np.eye(N) if R is None else _matrix("R", R, (N, N), f"control cost, N×N = {N}×{N}")
    _covariance("W", W, False, "process noise covariance")
    _covariance("V", V, True, "measurement noise covariance")
    _covariance("Q", Q, False, "state cost")
    _covariance("R", R, True, "control cost")
    if isinstance(L, bool) or not isinstance(L, int | np.integer) or L < 1:
        raise ScenarioError("L", f"must be an integer >= 1, got {L!r}")
    if L > M + N:
        raise ScenarioError("L", f"{L} channels exceed the M+N = {M + N} devices")
    for field_name, part, what, fix in (
        ("B", uncontrollable_part(A, B), "controllable: no actuator reaches",
         "give B a column that drives it"),
        ("C", uncontrollable_part(A.T, C.T), "observable: no sensor sees",
         "give C a row that measures it"),
    ):
        if part.shape[0]:
            pair = f"(A, {field_name})"
            modes = ", ".join(_mode(lam) for lam in np.sort_complex(np.linalg.eigvals(part)))
            raise ScenarioError(
                field_name, f"{pair} is not {what} the mode(s) of A at λ = {modes}; {fix}, "
                            "or remove the mode from the model")
    rng = np.random.default_rng(seed)
    trans = _chains(rng, M + N, int(L), bad_bias, stay_lo, stay_hi)
    recipe = {
        "plant": f"given A, B, C, W, V{given}; Q, R identity unless given",
        "channels": _CHANNELS,
        "bad_bias": bad_bias,
        "stay_lo": stay_lo,
        "stay_hi": stay_hi,
    }
    return Scenario(
        name=name, seed=seed, recipe=recipe, K=K, M=M, N=N, L=int(L),
        A=A, B=B, C=C, W=W, V=V, Q=Q, R=R,
        gains=np.asarray(DEFAULT_GAINS), transitions=trans,
    )
