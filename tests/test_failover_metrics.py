"""/metrics of fenced failover (docs/service.md, Scale-out): a standby's takeover counts
in ``wncs_plant_takeovers_total`` and sets ``wncs_plant_epoch`` to the new epoch; the
superseded owner counts the step-down in ``wncs_plant_stepdowns_total`` and no longer
reports an epoch; a deleted plant is no step-down. In-process, as tests/test_failover.py:
a router session, a owns the plants and b stands by for a."""

from __future__ import annotations

from prometheus_client.parser import text_string_to_metric_families
from test_failover import SPEC, _replicas, _wait, pair  # noqa: F401  (pair: the fixture)

from service.cluster import OWNER_KEY


def _samples(client) -> dict[tuple[str, str], float]:
    """(sample name, plant) -> value of the failover series of p1 and p2 on /metrics (the
    rule gives the plant default to one of the two)."""
    r = client.get("/metrics")
    assert r.status_code == 200
    out = {}
    for fam in text_string_to_metric_families(r.text):
        for s in fam.samples:
            if s.name.startswith(("wncs_plant_takeovers", "wncs_plant_stepdowns",
                                  "wncs_plant_epoch")) and s.labels["plant"] != "default":
                out[(s.name, s.labels["plant"])] = s.value
    return out


def test_takeover_and_step_down_on_metrics(pair):  # noqa: F811
    port, apps = pair
    a, b = apps["a"], apps["b"]
    for p in ("p1", "p2"):
        assert a.put(f"/v1/plants/{p}", json=SPEC).status_code == 200
    _wait(lambda: set(_replicas(b)) >= {"p1", "p2"}, what="the creation snapshots on b")
    assert _samples(a) == {("wncs_plant_epoch", "p1"): 0.0, ("wncs_plant_epoch", "p2"): 0.0}
    assert _samples(b) == {}
    # p1's owner gone as b sees it (a partition): b takes it over at epoch 1, a steps down
    b_cluster = b.app.state.svc.cluster
    b_cluster._token(OWNER_KEY.format(plant="p1", instance="a", epoch=0), False)
    _wait(lambda: b_cluster.epochs.get("p1") == 1, what="b took p1 over")
    _wait(lambda: "p1" not in a.app.state.svc.plants, what="a stepped down")
    assert _samples(b) == {("wncs_plant_takeovers_total", "p1"): 1.0,
                           ("wncs_plant_epoch", "p1"): 1.0}
    assert _samples(a) == {("wncs_plant_stepdowns_total", "p1"): 1.0,
                           ("wncs_plant_epoch", "p2"): 0.0}
    # p2 deleted by its owner: not a step-down, its epoch gone; b takes nothing over
    assert a.delete("/v1/plants/p2").status_code in (200, 204)
    assert _samples(a) == {("wncs_plant_stepdowns_total", "p1"): 1.0}
    _wait(lambda: "p2" not in _replicas(b), what="b dropped p2's snapshot")
    assert _samples(b) == {("wncs_plant_takeovers_total", "p1"): 1.0,
                           ("wncs_plant_epoch", "p1"): 1.0}
