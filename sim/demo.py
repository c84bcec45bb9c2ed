"""``make demo``: the service on the shipped model, driven live over HTTP and zenoh.

Starts ``python -m service`` with the zenoh front on free loopback ports, runs
the harness for ``slots`` slots at ``slot_ms`` over HTTP and over zenoh with the
default plant's policy (``gca``: the shipped actor, or its fallback when no
model is shipped), then the scenario's fallback (the best model-free policy stored for it,
what gca answers with when its model cannot) and ``csi_greedy+lqr`` (the paper's
benchmark) on the same seed for comparison,
prints J and the latency percentiles, and stops the service.

The zenoh run carries each slot as ``frames`` says: every device on its own key
(``per-device``), or one uplink and one downlink frame (``aggregated``, in ``encoding``
JSON or binary).

With the zenoh security options (:class:`sim.transports.ZenohAuth`) the service starts
secured with the same files (the credentials as its one user, the certificate as its own
and the client's, the ACL) and listens on tls/ when a certificate is given.
"""

from __future__ import annotations

from service.runtime import fallback_name, read_calibration
from wncs.scenario import load

from .harness import Harness, summary
from .paths import MODELS, scenario_path
from .service_proc import ServiceProcess, free_port
from .transports import HttpTransport, ZenohAuth, ZenohTransport, check_frames


def _drive(sc, transport, policy, slots, slot_ms, seed, zenoh=False):
    h = Harness(sc, transport, n_plants=1, seed=seed, slot_ms=slot_ms, pacing=True)
    spec = {"scenario": sc.name, "policy": policy, "seed": seed, "slot_ms": slot_ms}
    if zenoh:
        transport.create(h.ids[0], spec, sc.M, sc.N)
    else:
        transport.create(h.ids[0], spec)
    runs = h.run(slots)
    transport.close()
    return summary(runs, slots, h.dropped, h.dropped_note)


def main(scenario: str = "L5-N5-M5", slots: int = 1000, slot_ms: float = 10.0,
         seed: int = 0, auth: ZenohAuth | None = None, frames: str = "per-device",
         encoding: str = "json") -> int:
    check_frames(frames, encoding)
    sc = load(scenario_path(scenario))
    model = MODELS / f"gca-{sc.name}.onnx"
    fallback = fallback_name(read_calibration(MODELS / "loss_rates.json", sc))
    auth = auth or ZenohAuth()
    secured = auth.service_args()  # raises for options that cannot start a service
    zport = free_port()
    endpoint = f"{auth.scheme}/127.0.0.1:{zport}"
    print(f"starting the service (HTTP and zenoh {endpoint}"
          f"{', secured by the zenoh options given' if secured else ''}); model {model.name}: "
          f"{'shipped' if model.exists() else 'not shipped'}; fallback {fallback}")
    rows = []
    over = frames if frames == "per-device" else f"{encoding} frames"
    with ServiceProcess(free_port(), ["--zenoh", "--listen", endpoint, *secured]) as svc:
        for label, policy, tr, z in (
            ("gca over HTTP", "gca", HttpTransport(svc.url), False),
            (f"gca over zenoh ({over})", "gca",
             ZenohTransport(endpoint, create_url=svc.url, auth=auth, frames=frames,
                            encoding=encoding), True),
            (f"{fallback} (fallback) over HTTP", fallback, HttpTransport(svc.url), False),
            ("csi_greedy+lqr over HTTP", "csi_greedy+lqr", HttpTransport(svc.url), False),
        ):
            rep = _drive(sc, tr, policy, slots, slot_ms, seed, zenoh=z)
            rows.append((label, rep))
            print(f"  {label}: done ({rep['missed_slots']} missed slots)")
    print(f"\n{sc.name}, {slots} slots at {slot_ms} ms, seed {seed} (J per slot on this one "
          "run; the 100-episode evaluation is `python -m sim evaluate`)")
    print(f"{'run':<34}{'J_true':>12}{'J_est':>12}{'p50 ms':>9}{'p95 ms':>9}{'p99 ms':>9}"
          f"{'max ms':>9}{'misses':>8}{'fallback':>9}")
    for label, r in rows:
        lat = r["latency_ms"]
        print(f"{label:<34}{r['J_true']:>12.2f}{r['J_est'] or float('nan'):>12.2f}"
              f"{lat['p50']:>9.3f}{lat['p95']:>9.3f}{lat['p99']:>9.3f}{lat['max']:>9.3f}"
              f"{r['deadline_misses']:>8}{r['fallbacks']:>9}")
    return 0 if all(r["missed_slots"] == 0 for _, r in rows) else 1
