"""An exported actor (ONNX, SPEC §3 interface) as a batched policy for the simulator.

``reset`` / ``act`` / ``observe`` like :class:`wncs.policies.Policy`, so an ONNX file
can be evaluated by :func:`sim.env.run_policy` and ``python -m sim evaluate``. The
graph gives a_com and a_ctrl; κ, the mapping (the matching, or a DRL baseline's
mapping, named in the metadata) and the actuator masking happen here, outside the
graph. No torch.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from wncs.mappings import KNOWLEDGE, MAPPINGS, assign
from wncs.modelmeta import ModelMismatchError, check_model_metadata
from wncs.policies import PolicyError, make_scheduler
from wncs.scenario import Scenario

INPUTS = ("x_hat", "P", "u_prev", "csi")


# The check lives in wncs (shared with the service); these names stay for callers.
check_compatible = check_model_metadata

__all__ = ["OnnxPolicy", "ModelMismatchError", "check_compatible"]


class OnnxPolicy:
    """An exported actor as a batched codesign policy (deterministic).

    Parameters
    ----------
    path : str or Path
        The .onnx file (metadata as written by ``training.export``).
    scenario : Scenario
        Checked against the model's metadata (:class:`ModelMismatchError` if it differs).
    """

    no_contention = False

    def __init__(self, path, scenario: Scenario, threads: int = 1):
        try:
            import onnxruntime as ort
        except ImportError:  # pragma: no cover - onnxruntime is a declared dependency
            raise PolicyError("onnxruntime is not installed (pip install '.[service]')") from None
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(str(path), opts,
                                                providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types
            raise PolicyError(f"cannot load model {path}: {e}") from None
        self.meta = dict(self.session.get_modelmeta().custom_metadata_map)
        check_model_metadata(self.meta, scenario, Path(path).name)
        self.sc = scenario
        self.name = self.meta.get("policy", self.meta.get("algo", "gca"))
        self.mapping = self.meta.get("mapping", "gca")
        self.knowledge = self.meta.get("knowledge", "success")
        if self.knowledge not in KNOWLEDGE:
            raise ModelMismatchError(f"{Path(path).name}: unknown knowledge '{self.knowledge}'")
        if self.mapping not in MAPPINGS and not self.mapping.startswith("fixed:"):
            raise ModelMismatchError(f"{Path(path).name}: unknown mapping '{self.mapping}'")
        self.use_aoi = "aoi" in {i.name for i in self.session.get_inputs()}
        self.info = {k: self.meta[k] for k in ("algo", "episodes", "seed") if k in self.meta}
        self.scheduler = None
        if self.mapping.startswith("fixed:"):  # td3_ctrl: a fixed scheduler, learned control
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
