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


def _controllable(A, B):
    K = A.shape[0]
    blocks = [B]
    for _ in range(K - 1):
        blocks.append(A @ blocks[-1])
    return np.linalg.matrix_rank(np.hstack(blocks)) == K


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
) -> Scenario:
    """Draw a random scenario (SPEC §2), reproducible from ``seed``.

    A = T diag(λ) T⁻¹ with λ uniform in ``eig_range`` and T a random matrix with
    condition number ≤ ``max_cond`` (dense off-diagonal coupling); B, C standard
    normal; redrawn until (A, B) is controllable and (A, C) observable. Each
    (device, channel) pair gets a birth–death chain with its stay probability
    uniform in [stay_lo, stay_hi] and down/up bias ``bad_bias``.
    """
    rng = np.random.default_rng(seed)
    lo, hi = eig_range
    while True:
        lam = rng.uniform(lo, hi, size=K)
        while True:
            T = rng.standard_normal((K, K))
            if np.linalg.cond(T) <= max_cond:
                break
        A = T @ np.diag(lam) @ np.linalg.inv(T)
        B = rng.standard_normal((K, N))
        C = rng.standard_normal((M, K))
        if _controllable(A, B) and _controllable(A.T, C.T):
            break
    H = len(DEFAULT_GAINS)
    stays = rng.uniform(stay_lo, stay_hi, size=(M + N, L))
    trans = np.empty((M + N, L, H, H))
    for d in range(M + N):
        for l in range(L):
            trans[d, l] = birth_death_matrix(stays[d, l], bad_bias, H)
    recipe = {
        "A": "T diag(lambda) T^-1, lambda ~ U(eig_range), T ~ N(0,1) with cond(T) <= max_cond",
        "B": "N(0,1)",
        "C": "N(0,1)",
        "eig_range": [lo, hi],
        "max_cond": max_cond,
        "channels": "birth-death chain per (device, channel); stay ~ U(stay_lo, stay_hi); "
        "a move goes down w.p. r/(1+r), up w.p. 1/(1+r), r = bad_bias; "
        "a move past either end stays put",
        "bad_bias": bad_bias,
        "stay_lo": stay_lo,
        "stay_hi": stay_hi,
    }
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

