"""The lean per-plant stage histograms render as prometheus_client's own Histogram does."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest

from service.metrics import _US, STAGES, Metrics


def _family(text: str, name: str) -> list[str]:
    return sorted(line for line in text.splitlines()
                  if line.startswith(name) and not line.startswith("#"))


ns = st.integers(min_value=0, max_value=200_000_000)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(ns, ns, ns, ns), max_size=30), st.sampled_from(_US))
def test_stage_times_render_as_prometheus_histograms(steps, edge):
    """Same samples into the service's collector and into prometheus_client's Histogram
    and Counter (the reference): the exposition lines are equal, bucket edges included."""
    if steps:  # a value exactly on a bucket bound goes into that bucket (le = ≤)
        steps[0] = (round(edge * 1e9),) * 4
    m = Metrics()
    times = m.plant("p1")[0]
    ref = CollectorRegistry()
    h = Histogram("wncs_stage_seconds", "Time per step stage", ["plant", "stage"],
                  buckets=_US, registry=ref)
    c = Counter("wncs_steps", "Slots stepped", ["plant"], registry=ref)
    c.labels("p1")
    for stage in STAGES:
        h.labels("p1", stage)
    for row in steps:
        times.record(*row)
        c.labels("p1").inc()
        for stage, v in zip(STAGES, row, strict=True):
            h.labels("p1", stage).observe(v * 1e-9)
    got, want = generate_latest(m.registry).decode(), generate_latest(ref).decode()
    assert _family(got, "wncs_steps_total") == _family(want, "wncs_steps_total")
    g, w = _family(got, "wncs_stage_seconds"), _family(want, "wncs_stage_seconds")
    # sums: float addition order differs (ns summed as integers here)
    split = [(a.rsplit(" ", 1), b.rsplit(" ", 1)) for a, b in zip(g, w, strict=True)]
    for (name_g, v_g), (name_w, v_w) in split:
        assert name_g == name_w
        np.testing.assert_allclose(float(v_g), float(v_w), rtol=1e-12)
    assert len(g) == len(STAGES) * (len(_US) + 3)  # buckets + Inf, count, sum


def test_stage_times_of_each_plant_apart():
    m = Metrics()
    m.plant("a")[0].record(1, 2, 3, 4)
    m.plant("b")
    text = generate_latest(m.registry).decode()
    assert 'wncs_steps_total{plant="a"} 1.0' in text
    assert 'wncs_steps_total{plant="b"} 0.0' in text
    assert 'wncs_stage_seconds_count{plant="a",stage="total"} 1.0' in text
    assert 'wncs_stage_seconds_bucket{le="2.5e-05",plant="a",stage="total"} 1.0' in text
