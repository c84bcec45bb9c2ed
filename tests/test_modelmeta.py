"""The model-metadata check shared by the simulator and the service, on known answers."""

from __future__ import annotations

import pytest

from wncs.modelmeta import ModelMismatchError, check_model_metadata
from wncs.policies import PolicyError


def _meta(sc, **changes):
    """Metadata as training.export writes it (every value a string)."""
    meta = {"scenario": sc.name, "scenario_hash": sc.content_hash(), "K": str(sc.K),
            "M": str(sc.M), "N": str(sc.N), "L": str(sc.L), "mapping": "gca"}
    meta.update(changes)
    return {k: v for k, v in meta.items() if v is not None}


def _refusal(meta, sc) -> str:
    with pytest.raises(ModelMismatchError) as e:
        check_model_metadata(meta, sc, "actor.onnx")
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("actor.onnx: ")
    return msg


def test_matching_metadata_passes(small_scenario):
    sc = small_scenario
    check_model_metadata(_meta(sc), sc)
    check_model_metadata(_meta(sc, K=sc.K, M=sc.M), sc)  # ints read like their strings


def test_wrong_size_names_the_field_and_both_values(small_scenario):
    sc = small_scenario  # M = 3
    msg = _refusal(_meta(sc, M="4"), sc)
    assert msg == (f"actor.onnx: model has M = 4, scenario '{sc.name}' has M = 3; "
                   "train a model for this scenario")


@pytest.mark.parametrize("key", ["K", "M", "N", "L", "scenario_hash"])
def test_missing_key_names_the_field(small_scenario, key):
    sc = small_scenario
    msg = _refusal(_meta(sc, **{key: None}), sc)
    assert f"model metadata has no '{key}'" in msg and "training.export" in msg
    assert f"metadata has no '{key}'" in _refusal(_meta(sc, **{key: ""}), sc)


def test_wrong_hash_names_both_scenarios(small_scenario):
    sc = small_scenario
    msg = _refusal(_meta(sc, scenario="other", scenario_hash="ab" * 32), sc)
    assert msg == (f"actor.onnx: model was trained on scenario 'other' (hash abababababab), "
                   f"not on '{sc.name}' (hash {sc.content_hash()[:12]}); "
                   "train a model for this scenario")


def test_error_is_a_policy_error_and_the_sim_names_remain():
    from sim.onnx_policy import ModelMismatchError as SimError
    from sim.onnx_policy import check_compatible

    assert issubclass(ModelMismatchError, PolicyError) and issubclass(PolicyError, ValueError)
    assert SimError is ModelMismatchError and check_compatible is check_model_metadata
