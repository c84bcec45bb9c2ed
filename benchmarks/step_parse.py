"""Parse cost of a /step body: pydantic's StepRequest.model_validate_json (the schema
of the OpenAPI document, the 422's writer) against service.schemas.parse_step (msgspec),
at L5-N5-M5 and L20-N20-M20, in one run.

The body is a full slot's: the (M+N)×L CSI, every sensor's measurement and every
actuator's ACK, floats as ``repr`` writes them. Each figure is the per-call time of
``--repeat`` calls, timed one by one (perf_counter_ns), the two parsers interleaved in
rounds so that drift hits both; medians and p99 in µs, and the ratio of the medians.

    python benchmarks/step_parse.py [--repeat 20000]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from service.schemas import StepRequest, parse_step

ROOT = Path(__file__).resolve().parents[1]


def body(L: int, N: int, M: int, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    csi = 10.0 ** rng.uniform(-10, -3, size=(M + N, L))
    return json.dumps({
        "slot": 123456,
        "csi": csi.tolist(),
        "measurements": [{"sensor": m, "value": float(v)}
                         for m, v in enumerate(rng.normal(size=M))],
        "acks": list(range(N)),
    }).encode()


def timed(fn, raw: bytes, n: int) -> list[int]:
    out = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        fn(raw)
        out.append(time.perf_counter_ns() - t0)
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=20000)
    p.add_argument("--rounds", type=int, default=10)
    a = p.parse_args(argv)
    parsers = {"pydantic": StepRequest.model_validate_json, "msgspec": parse_step}
    print(f"per call, µs; {a.repeat} calls each, in {a.rounds} interleaved rounds")
    print(f"{'shape':<12} {'bytes':>6} {'parser':<9} {'p50':>8} {'p99':>8} {'ratio p50':>10}")
    for L, N, M in ((5, 5, 5), (20, 20, 20)):
        raw = body(L, N, M)
        assert parse_step(raw).model_dump() == StepRequest.model_validate_json(raw).model_dump()
        ns: dict[str, list[int]] = {k: [] for k in parsers}
        per = max(1, a.repeat // a.rounds)
        for fn in parsers.values():  # warm both
            timed(fn, raw, 200)
        for _ in range(a.rounds):
            for k, fn in parsers.items():
                ns[k] += timed(fn, raw, per)
        p50 = {k: float(np.median(v)) / 1e3 for k, v in ns.items()}
        for k, v in ns.items():
            p99 = float(np.percentile(v, 99)) / 1e3
            ratio = p50["pydantic"] / p50[k]
            shape = f"L{L}-N{N}-M{M}"
            print(f"{shape:<12} {len(raw):>6} {k:<9} {p50[k]:>8.1f} {p99:>8.1f} "
                  f"{ratio:>9.2f}×")


if __name__ == "__main__":
    main()
