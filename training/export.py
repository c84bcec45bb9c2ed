"""ONNX export of an actor (SPEC §3 interface) with its metadata, and the model check.

Inputs (float32): ``x_hat`` [B, K], ``P`` [B, K, K], ``u_prev`` [B, N], ``csi``
[B, M+N, L] raw linear gains, and ``aoi`` [B, M+N] when trained with the AoI
state. Outputs: ``a_com`` (sigmoid, before κ) and ``a_ctrl`` [B, N] in actuator
units. Normalisation and output scaling are inside the graph; κ, matching and
masking are not. Exported with the TorchScript exporter (``dynamo=False``,
opset 17, LayerNorm needs ≥ 17) so that ``onnxscript`` is not needed.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import onnx
import torch
from torch import nn

from wncs.modelmeta import ModelMismatchError, check_model_metadata

OPSET = 17
__all__ = ["export_actor", "load_checked", "ModelMismatchError", "git_commit"]


class _Exported(nn.Module):
    def __init__(self, actor):
        super().__init__()
        self.actor = actor

    def forward(self, x_hat, P, u_prev, csi):
        return self.actor(x_hat, P, u_prev, csi)


class _ExportedAoI(_Exported):
    def forward(self, x_hat, P, u_prev, csi, aoi):
        return self.actor(x_hat, P, u_prev, csi, aoi)


def git_commit(root=None) -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                             cwd=root or Path(__file__).resolve().parents[1], timeout=10)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def export_actor(actor, path, scenario, metadata: dict) -> Path:
    """Write ``actor`` to ``path`` (ONNX, opset 17) with metadata; runs ``onnx.checker``.

    metadata: at least ``algo``, ``mapping``, ``knowledge``, ``seed``, ``episodes``,
    ``eval_J``; scenario name, hash and sizes and the git commit are added here.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sc = scenario
    actor = actor.eval()
    wrapper = (_ExportedAoI if actor.use_aoi else _Exported)(actor).eval()
    B = 2
    args = [torch.zeros(B, sc.K), torch.eye(sc.K).expand(B, sc.K, sc.K).clone(),
            torch.zeros(B, sc.N), torch.full((B, sc.D, sc.L), 1e-7)]
    names = ["x_hat", "P", "u_prev", "csi"]
    if actor.use_aoi:
        args.append(torch.zeros(B, sc.D))
        names.append("aoi")
    dyn = {n: {0: "B"} for n in names + ["a_com", "a_ctrl"]}
    with torch.no_grad():
        torch.onnx.export(wrapper, tuple(args), str(path), input_names=names,
                          output_names=["a_com", "a_ctrl"], dynamic_axes=dyn,
                          opset_version=OPSET, dynamo=False)
    model = onnx.load(str(path))
    meta = {"scenario": sc.name, "scenario_hash": sc.content_hash(), "K": sc.K, "M": sc.M,
            "N": sc.N, "L": sc.L, "git_commit": git_commit(), "interface": "wncs-actor-1"}
    meta.update(metadata)
    del model.metadata_props[:]
    for k, v in meta.items():
        p = model.metadata_props.add()
        p.key, p.value = str(k), str(v)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def load_checked(path, scenario):
    """An onnxruntime session for ``path``; :class:`ModelMismatchError` for another scenario."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    meta = dict(sess.get_modelmeta().custom_metadata_map)
    check_model_metadata(meta, scenario, Path(path).name)
    return sess, meta
