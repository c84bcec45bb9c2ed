"""benchmarks.scale_out's tables without running a cluster: which clusters a run measures
(a configuration of both tables once), each table's efficiency against its own
1-instance cluster, and what the page says of the 10 % goal."""

from __future__ import annotations

import argparse

import pytest

from benchmarks.scale_out import _configs, _figures, _key, _shares, efficiency, report


def test_the_clusters_of_both_tables_each_once():
    assert _configs(32, None) == [(1, 32), (2, 32), (4, 32)]
    assert _configs(32, 16) == [(1, 32), (2, 32), (4, 32), (1, 16), (4, 64)]
    assert _configs(8, 3) == [(1, 8), (2, 8), (4, 8), (1, 3), (2, 6), (4, 12)]


def _run(n, plants, cpu, ru=None):
    st = {"p50": cpu, "p99": cpu}
    return {"instances": n, "plants": plants, "service_cpu_us": st,
            "router_cpu_us_per_msg": st, "driver_cpu_us": st, "round_ms": st,
            "plant_slots_per_cpu_s": 1e6 / cpu, "rusage_cpu_us": {"p50": ru or cpu},
            "missed": 0, "spread": {f"i{i}": plants // n for i in range(n)},
            "roles_us": {"loop": cpu, "zenoh": 0.0, "other": 0.0},
            "wakeups_per_plant_slot": 1.0, "mean_batch": plants / n}


@pytest.fixture
def res():
    runs = {_key(n, p): _run(n, p, cpu) for n, p, cpu in
            [(1, 32, 500.0), (2, 32, 550.0), (4, 32, 800.0), (1, 16, 600.0), (4, 64, 640.0)]}
    tables = {"fixed_total": efficiency(runs, ["1x32", "2x32", "4x32"]),
              "fixed_per_instance": efficiency(runs, ["1x16", "2x32", "4x64"])}
    clusters = {"runs": runs, "tables": tables, "idle_cpu_us_per_instance_s": 1.0,
                "idle_roles_us_per_instance_s": {"loop": 1.0, "zenoh": 0.0, "other": 0.0},
                "idle_wakeups_per_instance_s": 1.0}
    return {"command": "python -m benchmarks.scale_out", "machine": "m", "when": "w",
            "commit": "c", "loadavg": "1.0", "loadavg_after": "2.0", "clusters": clusters,
            "args": {"plants": 32, "plants_per_instance": 16, "windows": 2, "rounds": 2,
                     "policy": "gca"}}


def test_each_table_against_its_own_one_instance_cluster(res):
    t = res["clusters"]["tables"]
    assert t["fixed_total"]["efficiency"] == pytest.approx([1.0, 500 / 550, 500 / 800])
    # the same 2-instance cluster, against the other table's 1-instance cluster
    assert t["fixed_per_instance"]["efficiency"] == pytest.approx([1.0, 600 / 550, 600 / 640])


def test_the_page_says_which_table_meets_the_goal(res):
    text = report(res)
    assert "## A fixed total: 32 plants" in text and "## A fixed share: 16 plants" in text
    assert ("with a fixed share of 16 plants per instance, met with 2 instances (1.09), "
            "met with 4 instances (0.94)") in text
    assert ("with a fixed total of 32 plants, met with 2 instances (0.91), not met with 4 "
            "instances (0.62)") in text
    assert "(2 instances of 32 plants) is one cluster, measured once" in text
    assert "load average before the run 1.0, after it 2.0" in text


def test_a_second_batch_window_is_compared_config_by_config(res):
    c = res["clusters"]
    other = {k: _run(r["instances"], r["plants"], r["service_cpu_us"]["p50"] * 1.25)
             for k, r in c["runs"].items()}
    second = {"runs": other, "tables": {
        "fixed_total": efficiency(other, ["1x32", "2x32", "4x32"]),
        "fixed_per_instance": efficiency(other, ["1x16", "2x32", "4x64"])}}
    c["by_window"] = {"0.1": {"runs": c["runs"], "tables": c["tables"]}, "0": second}
    res["args"].update(batch_window=[0.1, 0.0], slot_ms=50.0)
    text = report(res)
    assert "a batch window of 0.1 of the plants' 50 ms slot budget" in text
    assert "## The batch windows side by side" in text
    assert "| 0 | 4 | 64 | 800 | 1.25 | 16.0 | 800.0 | 0 |" in text
    assert "| 0.1 | 4 | 64 | 640 | 1.00 |" in text
    assert ("Window 0, efficiency within 10 % of one instance: with the fixed share, met "
            "with 2 instances (1.09)") in text


def test_batch_windows_parse_as_distinct_shares():
    assert _shares("0.1,0") == (0.1, 0.0)
    for bad in ("0.1,0.1", "0.6", "-0.1", "x"):
        with pytest.raises((argparse.ArgumentTypeError, ValueError)):
            _shares(bad)


def _cluster(n, plants, cpu, rep, missed=0, batches=(10.0, 2.0)):
    return {"n": n, "plants": plants, "window": 0.1, "replicate": rep,
            "spread": {f"i{i}": plants // n for i in range(n)},
            "cpu": list(cpu), "routing": [1.0] * len(cpu), "driver": [2.0] * len(cpu),
            "round_ms": [3.0] * len(cpu), "wakeups": [1.0] * len(cpu),
            "rusage": list(cpu), "roles": [{"loop": c, "zenoh": 0.0, "other": 0.0}
                                            for c in cpu],
            "missed": missed, "batches": batches}


def test_replicates_of_a_configuration_are_pooled_not_overwritten():
    clusters = [_cluster(1, 8, [100.0, 110.0, 120.0], 0, missed=1),
                _cluster(1, 8, [200.0, 210.0, 220.0], 1, missed=2, batches=(30.0, 4.0)),
                _cluster(2, 8, [300.0], 0), _cluster(2, 8, [500.0], 1),
                _cluster(4, 8, [400.0], 0), _cluster(4, 8, [400.0], 1)]
    fig = _figures(clusters, 8, None)
    one = fig["runs"]["1x8"]
    # the median of all six windows, not of the last replicate's three
    assert one["service_cpu_us"]["p50"] == pytest.approx(160.0)
    assert one["missed"] == 3
    assert one["mean_batch"] == pytest.approx(40.0 / 6.0)
    assert fig["runs"]["2x8"]["service_cpu_us"]["p50"] == pytest.approx(400.0)
    assert fig["tables"]["fixed_total"]["efficiency"] == pytest.approx([1.0, 0.4, 0.4])
    assert len(clusters[0]["cpu"]) == 3  # the clusters themselves are left as they were
