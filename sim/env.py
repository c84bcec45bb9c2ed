"""The plant and radio stand-in, batched over B plants in lock-step, and its Gymnasium face.

Randomness (SPEC §2, common random numbers): each episode of each plant has five
independent streams seeded from (seed, purpose, episode) — channels, process
noise, measurement noise, packets, policy. Every stream is drawn in fixed
chunks of ``CHUNK`` slots whatever is scheduled (one packet uniform per device
per slot), so two policies run with the same seed face the same channel and
noise realisations, and a batch of B plants equals B single plants.

Slot t, in order: the policy sees s(t) = {x̂(t), P(t), u_rx(t−1), G(t)} and AoI;
it returns D(t) and u_tx(t); packets succeed where scheduled and
u < 1 − ε(γ); the controller updates on the sensor rows that arrived and
predicts; the true plant moves with u_rx(t) = Λ(t) u_tx(t); the channels move.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from wncs import estimator, plant
from wncs.channel import sample_states
from wncs.cost import aoi_next, cost_parts, true_cost
from wncs.matching import assign
from wncs.policies import Observation
from wncs.scenario import Scenario

CHUNK = 20  # slots drawn at a time; bounds memory at B = 256 and 40×20 chains
EVAL, TRAIN, CALIBRATION = 0, 1, 2  # stream purposes: evaluation seeds never meet training ones
STREAMS = ("channel", "process", "measurement", "packet", "policy")


class PlantStreams:
    """The five random streams of one episode of one plant, drawn chunk by chunk."""

    def __init__(self, scenario: Scenario, seed: int, episode: int, purpose: int = EVAL):
        ss = np.random.SeedSequence([int(seed), int(purpose), int(episode)])
        self.channel, self.process, self.measurement, self.packet, self.policy = (
            np.random.default_rng(s) for s in ss.spawn(len(STREAMS))
        )
        sc = scenario
        self.sc = sc
        self.Lw = _cov_sqrt(sc.W)
        self.Lv = _cov_sqrt(sc.V)
        self.channel_init = self.channel.random((sc.D, sc.L))

    def chunk(self):
        """Draws for the next CHUNK slots: dict of arrays with a leading slot axis."""
        sc = self.sc
        return {
            "channel": self.channel.random((CHUNK, sc.D, sc.L)),
            "w": self.process.standard_normal((CHUNK, sc.K)) @ self.Lw.T,
            "v": self.measurement.standard_normal((CHUNK, sc.M)) @ self.Lv.T,
            "packet": self.packet.random((CHUNK, sc.D)),
        }


def _cov_sqrt(W):
    """A square root L with L Lᵀ = W (Cholesky, or eigen-decomposition when W is singular)."""
    try:
        return np.linalg.cholesky(W)
    except np.linalg.LinAlgError:
        ev, U = np.linalg.eigh(W)
        return U @ np.diag(np.sqrt(np.clip(ev, 0, None)))


class PlantRadio:
    """The true plants and their radio, B in lock-step: what the simulator owns.

    Per slot: :meth:`transmit` draws which scheduled devices get through and
    the sensor values y(t); :meth:`advance` applies u_rx(t) to the true plant
    (clipped to ±x_max) and moves the channels to G(t+1).
    """

    def __init__(self, scenario: Scenario, n_plants: int):
        self.sc = scenario
        self.B = int(n_plants)
        self._succ = scenario.success  # (H,)
        self._gains = scenario.gains
        self._cum = scenario.cum_transitions  # (D, L, H, H)
        self._dl = (np.arange(scenario.D)[:, None], np.arange(scenario.L)[None, :])

    def reset(self, seed: int, episodes=None, purpose: int = EVAL):
        """Start B episodes; ``episodes`` (default 0..B−1) index the CRN streams."""
        sc = self.sc
        episodes = np.arange(self.B) if episodes is None else np.asarray(episodes)
        if len(episodes) != self.B:
            raise ValueError(f"episodes has {len(episodes)} entries, expected B = {self.B}")
        self.streams = [PlantStreams(sc, seed, e, purpose) for e in episodes]
        self.episodes = episodes
        u0 = np.stack([s.channel_init for s in self.streams])  # (B, D, L)
        self.h = sample_states(sc.cum_stationary[None], u0)
        self.x = np.zeros((self.B, sc.K))
        self.t = 0
        self._draws = None

    @property
    def csi(self):
        """G(t): linear gains (B, M+N, L)."""
        return self._gains[self.h]

    def _slot_draws(self):
        k = self.t % CHUNK
        if k == 0 or self._draws is None:
            chunks = [s.chunk() for s in self.streams]
            self._draws = {key: np.stack([c[key] for c in chunks]) for key in chunks[0]}
        self._r = {key: a[:, k] for key, a in self._draws.items()}
        return self._r

    def transmit(self, D, no_contention: bool = False):
        """Slot t's packets under assignment D (B, M+N, L).

        Returns
        -------
        delivered : ndarray (B, M+N) of bool
            Sensor packet arrived / actuator command decoded.
        p : ndarray (B, M+N)
            1 − ε on the assigned channel, 0 when unassigned.
        y : ndarray (B, M)
            y(t) = C x(t) + v(t) (what a sensor sends; only delivered rows reach the controller).
        """
        r = self._slot_draws()
        D = np.asarray(D, dtype=bool)
        has = D.any(axis=2)
        ch = D.argmax(axis=2)
        h_assigned = np.take_along_axis(self.h, ch[:, :, None], axis=2)[:, :, 0]
        p = np.where(has, self._succ[h_assigned], 0.0)
        delivered = np.ones_like(has) if no_contention else r["packet"] < p
        return delivered, p, plant.measure(self.x, r["v"], self.sc.C)

    def advance(self, u_rx):
        """x(t+1) = clip(A x + B u_rx + w); G(t+1) by one inverse-CDF draw per chain."""
        r = self._r
        self.x = plant.step(self.x, u_rx, r["w"], self.sc.A, self.sc.B, self.sc.x_max)
        rows = self._cum[self._dl[0], self._dl[1], self.h]  # (B, D, L, H)
        self.h = sample_states(rows, r["channel"])
        self.t += 1


class BatchedEnv:
    """B plants in lock-step on numpy arrays (float64): the training and evaluation workhorse.

    The true plants and radio (:class:`PlantRadio`) plus the controller side:
    the mKF, u_rx(t−1) and the AoI. No autoreset: every plant starts together
    at :meth:`reset` and all are truncated together after ``horizon`` slots
    (slot ``horizon − 1`` is a truncation, not a terminal); the caller resets.

    Attributes after :meth:`reset` / :meth:`step` (B plants):
    ``x`` (B, K) true state, ``h`` (B, M+N, L) channel state indices,
    ``x_hat`` (B, K), ``P`` (B, K, K), ``u_prev`` (B, N), ``aoi`` (B, M+N),
    ``t`` slot index.
    """

    def __init__(self, scenario: Scenario, n_plants: int, horizon: int = 100):
        self.sc = scenario
        self.B = int(n_plants)
        self.horizon = int(horizon)
        self.radio = PlantRadio(scenario, n_plants)

    x = property(lambda self: self.radio.x)
    h = property(lambda self: self.radio.h)
    t = property(lambda self: self.radio.t)
    streams = property(lambda self: self.radio.streams)
    episodes = property(lambda self: self.radio.episodes)
    csi = property(lambda self: self.radio.csi, doc="G(t): linear gains (B, M+N, L).")

    def reset(self, seed: int, episodes=None, purpose: int = EVAL):
        """Start B episodes; ``episodes`` (default 0..B−1) index the CRN streams."""
        sc = self.sc
        self.radio.reset(seed, episodes, purpose)
        self.x_hat = np.zeros((self.B, sc.K))
        self.P = np.zeros((self.B, sc.K, sc.K))
        self.u_prev = np.zeros((self.B, sc.N))
        self.aoi = np.zeros((self.B, sc.D), dtype=np.int64)
        return self.observation()

    def policy_rngs(self):
        """The policy stream of every plant (for randomised schedulers)."""
        return [s.policy for s in self.radio.streams]

    def observation(self) -> Observation:
        return Observation(
            t=np.full(self.B, self.t, dtype=np.int64),
            x_hat=self.x_hat, P=self.P, u_prev=self.u_prev, csi=self.csi, aoi=self.aoi,
        )

    def step(self, D, u_tx, no_contention: bool = False):
        """Play slot t with assignment D (B, M+N, L) bool and commands u_tx (B, N).

        Returns
        -------
        obs : Observation
            s(t+1).
        info : dict of arrays (B, …)
            ``cost`` c(t) and its parts ``state``, ``estimation``, ``control``;
            ``true_cost``; ``delivered`` (B, M+N) bool; ``u_rx`` (B, N);
            ``success_prob`` (B, M+N), 1 − ε on the assigned channel (0 unassigned).
        truncated : bool
            True after slot ``horizon − 1``.
        """
        sc = self.sc
        delivered, p, y = self.radio.transmit(D, no_contention)
        received, acked = delivered[:, : sc.M], delivered[:, sc.M :]
        u_rx = np.where(acked, u_tx, 0.0)

        state, est, ctrl = cost_parts(self.x_hat, self.P, u_rx, sc.Q, sc.R)
        tc = true_cost(self.x, u_rx, sc.Q, sc.R)

        self.x_hat, self.P = estimator.step(
            self.x_hat, self.P, y, received, u_rx, sc.A, sc.B, sc.C, sc.V, sc.W
        )
        self.radio.advance(u_rx)
        self.u_prev = u_rx
        self.aoi = aoi_next(self.aoi, delivered)
        info = {
            "cost": state + est + ctrl, "state": state, "estimation": est, "control": ctrl,
            "true_cost": tc, "delivered": delivered, "u_rx": u_rx, "success_prob": p,
        }
        return self.observation(), info, self.t >= self.horizon


def run_policy(env: BatchedEnv, policy, seed: int, episodes=None, purpose: int = EVAL,
               slots: int | None = None, on_slot=None):
    """Run one batch of episodes of a policy; returns per-plant per-slot arrays.

    Returns
    -------
    dict with ``cost``, ``state``, ``estimation``, ``control``, ``true_cost`` of
    shape (B, T), and ``delivered`` (T, B, M+N) bool, ``assigned`` (T, B, M+N) bool.
    """
    obs = env.reset(seed, episodes, purpose)
    policy.reset(env.policy_rngs())
    T = slots or env.horizon
    keys = ("cost", "state", "estimation", "control", "true_cost")
    out = {k: np.empty((env.B, T)) for k in keys}
    delivered = np.empty((T, env.B, env.sc.D), dtype=bool)
    assigned = np.empty((T, env.B, env.sc.D), dtype=bool)
    for t in range(T):
        D, u = policy.act(obs)
        obs, info, _ = env.step(D, u, no_contention=policy.no_contention)
        policy.observe(D, info["delivered"])
        for k in keys:
            out[k][:, t] = info[k]
        delivered[t] = info["delivered"]
        assigned[t] = D.any(axis=2)
        if on_slot is not None:
            on_slot(t, D, u, info)
    out["delivered"] = delivered
    out["assigned"] = assigned
    return out


class CodesignEnv(gym.Env):
    """One plant of a scenario as a Gymnasium environment (``wncs/Codesign-v0``).

    Observation (float32 Dict): ``x_hat`` (K,), ``P`` (K, K), ``u_prev`` (N,),
    ``csi`` (M+N, L) linear gains, ``aoi`` (M+N,).
    Action (Dict): ``weights`` in [0, 1]^{(M+N)×L} — turned into the channel
    assignment by max-weight matching, pairs of weight ≤ 1e-6 dropped (a 0/1
    matrix that is itself an assignment is kept as it is) — and ``u`` (N,), the
    commands (applied only where the actuator is scheduled and decodes).
    Reward −c(t), c the one-step cost of SPEC §2. Episodes end by truncation
    after ``horizon`` slots (never terminated). ``info`` carries the slot's
    channel facts: ``delivered``, ``assignment``, ``success_prob``, ``gain_state``,
    the cost parts and ``true_cost``.

    ``reset(seed=s, options={"episode": e, "purpose": p})`` selects the CRN
    streams (s, p, e); a reset without a seed moves to the next episode.
    """

    metadata = {"render_modes": []}

    def __init__(self, scenario: Scenario | str | None = None, horizon: int = 100,
                 u_max: float = 1e3):
        from wncs.scenario import load

        if scenario is None or isinstance(scenario, str):
            from .paths import default_scenario_path

            scenario = load(scenario or default_scenario_path())
        self.sc = scenario
        sc = scenario
        self._env = BatchedEnv(sc, 1, horizon)
        f32 = np.float32
        self.observation_space = spaces.Dict({
            "x_hat": spaces.Box(-np.inf, np.inf, (sc.K,), f32),
            "P": spaces.Box(-np.inf, np.inf, (sc.K, sc.K), f32),
            "u_prev": spaces.Box(-np.inf, np.inf, (sc.N,), f32),
            "csi": spaces.Box(0.0, 1.0, (sc.D, sc.L), f32),
            "aoi": spaces.Box(0.0, np.inf, (sc.D,), f32),
        })
        self.action_space = spaces.Dict({
            "weights": spaces.Box(0.0, 1.0, (sc.D, sc.L), f32),
            "u": spaces.Box(-u_max, u_max, (sc.N,), f32),
        })
        self._seed = None
        self._episode = -1

    def _obs(self, o: Observation):
        f32 = np.float32
        return {
            "x_hat": o.x_hat[0].astype(f32), "P": o.P[0].astype(f32),
            "u_prev": o.u_prev[0].astype(f32), "csi": o.csi[0].astype(f32),
            "aoi": o.aoi[0].astype(f32),
        }

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = options or {}
        if seed is not None:
            self._seed = int(seed)
            self._episode = int(options.get("episode", 0))
        else:
            if self._seed is None:
                self._seed = int(self.np_random.integers(2**31))
            self._episode = int(options.get("episode", self._episode + 1))
        self._purpose = int(options.get("purpose", EVAL))
        o = self._env.reset(self._seed, [self._episode], self._purpose)
        return self._obs(o), {"episode": self._episode, "gain_state": self._env.h[0].copy()}

    @property
    def policy_rng(self):
        """The episode's policy stream (for randomised schedulers)."""
        return self._env.streams[0].policy

    def step(self, action):
        w = np.asarray(action["weights"], dtype=np.float64)
        D = assign(w)[None]
        u = np.asarray(action["u"], dtype=np.float64)[None]
        o, info, trunc = self._env.step(D, u)
        out = {k: (v[0] if isinstance(v, np.ndarray) else v) for k, v in info.items()}
        out["assignment"] = D[0]
        out["gain_state"] = self._env.h[0].copy()
        return self._obs(o), -float(out["cost"]), False, bool(trunc), out
