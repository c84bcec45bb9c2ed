"""openapi/openapi.json is generated from the app; this fails when it drifts."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_openapi_matches_app(tmp_path):
    out = tmp_path / "openapi.json"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "export-openapi"), str(out)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    committed = (ROOT / "openapi" / "openapi.json").read_text()
    assert out.read_text() == committed, (
        "openapi/openapi.json drifted from the app: run scripts/export-openapi "
        "openapi/openapi.json and commit it"
    )


def test_openapi_has_step_contract_and_examples():
    schema = json.loads((ROOT / "openapi" / "openapi.json").read_text())
    step = schema["paths"]["/step"]["post"]
    ref = step["requestBody"]["content"]["application/json"]["schema"]["$ref"]
    assert ref == "#/components/schemas/StepRequest"
    comps = schema["components"]["schemas"]
    assert comps["StepRequest"]["examples"][0]["slot"] == 17
    assert comps["StepReply"]["examples"][0]["timing_us"]["total"] == 90
    assert comps["StepRequest"]["additionalProperties"] is False
    assert {"200", "409", "422"} <= set(step["responses"])
    for path in ("/v1/plants/{plant_id}", "/v1/plants/{plant_id}/reset",
                 "/v1/plants/{plant_id}/state", "/v1/model", "/healthz", "/readyz", "/metrics"):
        assert path in schema["paths"]


def test_openapi_documents_every_status_and_the_token():
    """Each operation names the statuses the service answers it with (SPEC §5, "Failure
    model"); the guarded ones name the bearer scheme and 401 (the reads: as an option)."""
    schema = json.loads((ROOT / "openapi" / "openapi.json").read_text())
    paths = schema["paths"]
    expect = {
        ("post", "/step"): {"200", "401", "409", "413", "422", "503"},
        ("post", "/v1/plants/{plant_id}/step"): {"200", "401", "404", "409", "413", "422",
                                                 "503"},
        ("put", "/v1/plants/{plant_id}"): {"200", "401", "413", "422", "503"},
        ("delete", "/v1/plants/{plant_id}"): {"204", "401", "404", "409", "422", "503"},
        ("get", "/v1/plants/{plant_id}"): {"200", "401", "404", "422", "503"},
        ("post", "/v1/plants/{plant_id}/reset"): {"200", "401", "404", "422", "503"},
        ("get", "/v1/plants/{plant_id}/state"): {"200", "401", "404", "422", "503"},
        ("get", "/v1/model"): {"200", "401", "404", "422", "503"},
        ("get", "/v1/plants"): {"200", "401", "503"},
        ("get", "/metrics"): {"200", "401", "503"},
        ("get", "/readyz"): {"200", "503"},
        ("get", "/healthz"): {"200"},
    }
    for op in expect:  # a plant another instance serves: the owner's address (scale-out)
        if op[1] == "/step" or op[1].startswith("/v1/plants/") or op[1] == "/v1/model":
            expect[op] = expect[op] | {"307"}
    for (method, path), statuses in expect.items():
        op = paths[path][method]
        assert set(op["responses"]) == statuses, (method, path, sorted(op["responses"]))
        if "401" not in statuses:
            assert "security" not in op, (method, path)
        elif method == "get":  # the read token is the service's option: so is the scheme
            assert op["security"] == [{"bearer": []}, {}], (method, path)
        else:
            assert op["security"] == [{"bearer": []}], (method, path)
    assert schema["components"]["securitySchemes"]["bearer"] == {
        "type": "http", "scheme": "bearer",
        "description": schema["components"]["securitySchemes"]["bearer"]["description"]}
    comps = schema["components"]["schemas"]
    seed = comps["PlantConfig"]["properties"]["seed"]
    assert seed["type"] == "integer" and seed["minimum"] == 0
    assert comps["StepRequest"]["properties"]["slot"]["maximum"] == 2**63 - 1
