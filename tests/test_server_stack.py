"""The HTTP server option: ``--server uvicorn|granian`` (``WNCS_SERVER``) chosen as set, and on
each the service starts, steps a plant as in process, keeps the slot semantics and stops
through its lifespan (state written at shutdown)."""

from __future__ import annotations

import http.client
import json

import pytest
from pydantic import ValidationError

from service.__main__ import settings_from
from service.config import Settings
from sim.harness import Harness, summary
from sim.paths import default_scenario_path
from sim.service_proc import ServiceProcess, free_port
from sim.transports import HttpTransport, InprocTransport
from wncs.scenario import load

SERVERS = ("uvicorn", "granian")
SLOTS = 60


def test_server_setting_from_flag_and_environment(monkeypatch):
    monkeypatch.delenv("WNCS_SERVER", raising=False)
    assert settings_from([]).server == Settings().server
    assert settings_from(["--server", "granian"]).server == "granian"
    monkeypatch.setenv("WNCS_SERVER", "granian")
    assert Settings().server == "granian"
    assert settings_from([]).server == "granian"
    assert settings_from(["--server", "uvicorn"]).server == "uvicorn"  # the flag over it
    monkeypatch.setenv("WNCS_SERVER", "gunicorn")
    with pytest.raises(ValidationError, match="server"):
        Settings()
    monkeypatch.delenv("WNCS_SERVER")
    with pytest.raises(SystemExit):
        settings_from(["--server", "gunicorn"])


def _run(sc, transport):
    h = Harness(sc, transport, n_plants=1, seed=0, pacing=False)
    for pid in h.ids:
        transport.create(pid, {"scenario": sc.name, "policy": "sa_aoi+sa_lqr", "seed": 0})
    runs = h.run(SLOTS)
    transport.close()
    return runs[0], summary(runs, SLOTS, h.dropped, h.dropped_note)


@pytest.fixture(scope="module")
def sc():
    return load(default_scenario_path())


@pytest.fixture(scope="module")
def inproc_run(sc):
    return _run(sc, InprocTransport())[0]


def _post(port: int, path: str, body: bytes) -> tuple[int, bytes, dict]:
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    c.request("POST", path, body=body, headers={"Content-Type": "application/json"})
    r = c.getresponse()
    out = r.status, r.read(), {k.lower(): v for k, v in r.getheaders()}
    c.close()
    return out


@pytest.mark.parametrize("server", SERVERS)
def test_service_steps_on_server(server, sc, inproc_run, tmp_path):
    state = tmp_path / "state"
    with ServiceProcess(free_port(), ["--server", server, "--state-dir", str(state),
                                      "--state-every", "1000"]) as svc:
        run, rep = _run(sc, HttpTransport(svc.url))
        # lock-step over this server: the in-process trajectory to the bit
        assert run.missed == 0 and rep["dropped"] == 0 and rep["missed_slots"] == 0
        assert run.true_cost == inproc_run.true_cost
        assert run.est_cost == inproc_run.est_cost

        csi = json.dumps([[1e-7] * sc.L] * sc.D)
        body = b'{"slot": 5, "csi": %s}' % csi.encode()
        st, first, headers = _post(svc.port, "/step", body)
        assert st == 200 and json.loads(first)["slot"] == 5
        assert headers["content-type"] == "application/json"
        assert int(headers["content-length"]) == len(first)
        st, again, _ = _post(svc.port, "/step", body)  # the same slot, the same body
        assert (st, again) == (200, first)
        st, other, _ = _post(svc.port, "/step", b'{"slot": 4, "csi": %s}' % csi.encode())
        assert st == 409, other
        st, bad, _ = _post(svc.port, "/step", b'{"slot": 6, "csi": [[1.0]]}')
        assert st == 422 and "csi" in bad.decode(), bad
        c = http.client.HTTPConnection("127.0.0.1", svc.port, timeout=10)
        c.request("GET", "/readyz")
        assert json.loads(c.getresponse().read())["ready"] is True
        c.close()
        svc.stop()  # SIGTERM: the lifespan's shutdown writes every plant's state
        # uvicorn re-raises the signal once it has shut down; granian returns
        assert svc.proc.returncode in (0, -15)
    snap = json.loads((state / "default.json").read_text())
    assert snap["state"]["slot"] == 5
