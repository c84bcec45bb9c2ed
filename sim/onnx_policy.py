"""An exported actor (ONNX, SPEC §3 interface) as a batched policy for the simulator.

κ, the matching and the masking happen outside the graph (``wncs.policies.decide``).
"""

from __future__ import annotations

import numpy as np

from wncs.policies import KNOWLEDGE, PolicyError, decide
from wncs.scenario import Scenario


class OnnxPolicy:
    """Deterministic policy from an ``.onnx`` actor; refuses a model made for another scenario."""

    no_contention = False
    randomised = False

    def __init__(self, path, scenario: Scenario, threads: int = 1):
        try:
            import onnxruntime as ort
        except ImportError:  # pragma: no cover - onnxruntime is a declared dependency
            raise PolicyError("onnxruntime is not installed (pip install '.[service]')") from None
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types
            raise PolicyError(f"cannot load model {path}: {e}") from None
        meta = self.session.get_modelmeta().custom_metadata_map
        self.meta = dict(meta)
        self.sc = scenario
        check_model_metadata(self.meta, scenario, str(path))
        self.kind = self.meta.get("knowledge", "success")
        if self.kind not in KNOWLEDGE:
            raise PolicyError(f"model {path}: unknown knowledge '{self.kind}'")
        self.inputs = [i.name for i in self.session.get_inputs()]
        self.name = self.meta.get("algo", "gca")
        self.info = {k: self.meta[k] for k in ("algo", "episodes", "seed") if k in self.meta}

    def reset(self, rngs):
        pass

    def observe(self, D, delivered):
        pass

    def act(self, obs):
        f32 = np.float32
        feed = {
            "x_hat": obs.x_hat.astype(f32), "P": obs.P.astype(f32),
            "u_prev": obs.u_prev.astype(f32), "csi": obs.csi.astype(f32),
        }
        if "aoi" in self.inputs:
            feed["aoi"] = obs.aoi.astype(f32)
        a_com, a_ctrl = self.session.run(["a_com", "a_ctrl"], feed)
        return decide(a_com, a_ctrl, obs.csi, self.sc, self.kind)


def check_model_metadata(meta: dict, scenario: Scenario, where: str = "model") -> None:
    """Refuse, in one line, a model whose scenario hash or sizes differ from ``scenario``."""
    for key in ("K", "M", "N", "L"):
        if key in meta and int(meta[key]) != getattr(scenario, key):
            raise PolicyError(
                f"{where} was trained for {key} = {meta[key]}, scenario '{scenario.name}' has "
                f"{key} = {getattr(scenario, key)}"
            )
    h = meta.get("scenario_hash")
    if h and h != scenario.content_hash():
        raise PolicyError(
            f"{where} was trained on scenario hash {h[:12]}…, '{scenario.name}' has "
            f"{scenario.content_hash()[:12]}… (a different scenario)"
        )
