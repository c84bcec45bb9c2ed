"""Is an exported actor's metadata the scenario's? One check for simulator and service.

An exported actor carries the sizes ``K, M, N, L`` and the ``scenario_hash``
(:meth:`wncs.scenario.Scenario.content_hash`) of the scenario it was trained on
as ONNX metadata strings. :func:`check_model_metadata` compares them with a
scenario and refuses, in one line that says the fix, a model built for another
one. It reads a plain dict: loading the model is the caller's business.
"""

from __future__ import annotations

from .policies import PolicyError
from .scenario import Scenario

SIZES = ("K", "M", "N", "L")
_REEXPORT = "export it with training.export, which writes the scenario's sizes and hash"


class ModelMismatchError(PolicyError):
    """The model was trained for another scenario (content hash or sizes differ)."""


def _missing(meta: dict, key: str) -> bool:
    value = meta.get(key)
    return value is None or (isinstance(value, str) and not value.strip())


def check_model_metadata(meta: dict, scenario: Scenario, name: str = "model") -> None:
    """Raise :class:`ModelMismatchError` unless ``meta`` was written for ``scenario``.

    Parameters
    ----------
    meta : dict of str
        The model's metadata (ONNX ``custom_metadata_map``): ``K``, ``M``, ``N``,
        ``L`` and ``scenario_hash`` are read; ``scenario`` names it in the message.
    scenario : Scenario
    name : str
        How the message names the model (its file name).
    """
    for key in SIZES:
        if _missing(meta, key):
            raise ModelMismatchError(f"{name}: model metadata has no '{key}'; {_REEXPORT}")
        want, have = getattr(scenario, key), meta[key]
        if str(have).strip() != str(want):
            raise ModelMismatchError(
                f"{name}: model has {key} = {have}, scenario '{scenario.name}' has "
                f"{key} = {want}; train a model for this scenario")
    if _missing(meta, "scenario_hash"):
        raise ModelMismatchError(f"{name}: model metadata has no 'scenario_hash'; {_REEXPORT}")
    h = scenario.content_hash()
    if meta["scenario_hash"] != h:
        raise ModelMismatchError(
            f"{name}: model was trained on scenario '{meta.get('scenario')}' (hash "
            f"{str(meta['scenario_hash'])[:12]}), not on '{scenario.name}' (hash {h[:12]}); "
            f"train a model for this scenario")
