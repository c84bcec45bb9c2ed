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
