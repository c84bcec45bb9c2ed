"""A wncs-style policy that runs an exported actor (.onnx) with onnxruntime.

``reset`` / ``act`` / ``observe`` like :class:`wncs.policies.Policy`, so an ONNX
file can be evaluated by :func:`sim.env.run_policy`. The graph gives a_com and
a_ctrl; κ, the matching (or the baseline's mapping) and the actuator masking
happen here, outside the graph (SPEC §3). Imports numpy, onnxruntime and wncs
only (plus the torch-free :mod:`training.embedding`): no torch.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort

from wncs.policies import make_scheduler

from .embedding import assign

INPUTS = ("x_hat", "P", "u_prev", "csi")


class ModelMismatchError(ValueError):
    """The model was trained for another scenario (content hash or sizes differ)."""


def read_metadata(session: ort.InferenceSession) -> dict:
    return dict(session.get_modelmeta().custom_metadata_map)


def check_compatible(meta: dict, scenario, path="model") -> None:
    """Refuse, in one line, a model whose sizes or scenario hash differ from the scenario's."""
    for key in ("K", "M", "N", "L"):
        want = getattr(scenario, key)
        have = meta.get(key)
        if have is None or int(have) != want:
            raise ModelMismatchError(
                f"{path}: model has {key} = {have}, scenario '{scenario.name}' has "
                f"{key} = {want}; train a model for this scenario")
    h = scenario.content_hash()
    if meta.get("scenario_hash") != h:
        raise ModelMismatchError(
            f"{path}: model was trained on scenario '{meta.get('scenario')}' (hash "
            f"{str(meta.get('scenario_hash'))[:12]}), not on '{scenario.name}' (hash {h[:12]})")


class OnnxPolicy:
    """An exported actor as a batched codesign policy.

    Parameters
    ----------
    path : str or Path
        The .onnx file (metadata as written by :mod:`training.export`).
    scenario : Scenario
        Checked against the model's metadata (:class:`ModelMismatchError` if it differs).
    """

    no_contention = False

    def __init__(self, path, scenario, threads: int = 1):
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        self.meta = read_metadata(self.session)
        check_compatible(self.meta, scenario, Path(path).name)
        self.sc = scenario
        self.name = self.meta.get("policy", self.meta.get("algo", "gca"))
        self.mapping = self.meta.get("mapping", "gca")
        self.knowledge = self.meta.get("knowledge", "success")
        self.use_aoi = "aoi" in {i.name for i in self.session.get_inputs()}
        self.scheduler = None
        if self.mapping.startswith("fixed:"):
            self.scheduler = make_scheduler(self.mapping.split(":", 1)[1], scenario)

    @property
    def randomised(self) -> bool:
        return bool(self.scheduler is not None and self.scheduler.randomised)

    def reset(self, rngs):
        if self.scheduler is not None:
            self.scheduler.reset(rngs)

    def forward(self, obs):
        """Raw graph outputs (a_com, a_ctrl) for an Observation."""
        feeds = {k: np.asarray(getattr(obs, k), dtype=np.float32) for k in INPUTS}
        if self.use_aoi:
            feeds["aoi"] = np.asarray(obs.aoi, dtype=np.float32)
        a_com, a_ctrl = self.session.run(["a_com", "a_ctrl"], feeds)
        return a_com, a_ctrl

    def act(self, obs):
        a_com, a_ctrl = self.forward(obs)
        if self.scheduler is not None:
            D = self.scheduler.schedule(obs)
        else:
            D = assign(self.sc, self.mapping, a_com, obs.csi, self.knowledge)
        scheduled = D[:, self.sc.M:].any(axis=2)
        return D, np.where(scheduled, a_ctrl.astype(np.float64), 0.0)

    def observe(self, D, delivered):
        if self.scheduler is not None:
            self.scheduler.observe(D, delivered)
