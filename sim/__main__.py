"""Command line of the simulator: ``python -m sim evaluate | loss-rates | make-scenarios``.

Errors in the input (a scenario that is not valid, an unknown policy) end the
command with a one-line message on stderr and exit status 2, no traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from wncs.policies import PolicyError, policy_names
from wncs.scenario import ScenarioError, load

from .paths import scenario_path


def _fmt(v, se=None):
    if v is None:
        return "not converged"
    if not math.isfinite(v):
        return str(v)
    s = f"{v:.4g}" if abs(v) >= 1e4 else f"{v:.2f}"
    if se is not None and math.isfinite(se):
        s += f" ± {se:.3g}" if abs(se) >= 1e4 else f" ± {se:.2f}"
    return s


def format_table(rows) -> str:
    head = (f"{'policy':<26} {'J ± se':>24} {'J_true':>12} {'estimation':>11} "
            f"{'control':>11} {'state':>12}")
    lines = [head, "-" * len(head)]
    for r in rows:
        if r.get("J") is None:
            lines.append(f"{r['policy']:<26} {'not converged':>24}")
            continue
        p = r["parts"]
        lines.append(
            f"{r['policy']:<26} {_fmt(r['J'], r['J_se']):>24} {_fmt(r['J_true']):>12} "
            f"{_fmt(p['estimation']):>11} {_fmt(p['control']):>11} {_fmt(p['state']):>12}"
        )
    return "\n".join(lines)


def _public(row: dict) -> dict:
    keep = ("policy", "scenario", "episodes", "seed", "J", "J_se", "J_true", "parts")
    out = {k: row.get(k) for k in keep}
    if row.get("J") is None:
        out["converged"] = False
    return out


def cmd_evaluate(args) -> int:
    from .evaluate import evaluate, evaluate_all

    sc = load(scenario_path(args.scenario))
    if args.policy == "all":
        rows = evaluate_all(sc, args.episodes, args.seed)
    elif args.policy.endswith(".onnx"):
        from .onnx_policy import OnnxPolicy

        pol = OnnxPolicy(args.policy, sc)
        rows = [evaluate(sc, pol.name, args.episodes, args.seed, policy=pol)]
        rows[0]["policy"] = args.policy
    else:
        if args.policy not in policy_names():
            # make_policy gives the precise reason (unknown name, needs a model, …)
            from wncs.policies import make_policy

            make_policy(args.policy, sc, {})
        rows = [evaluate(sc, args.policy, args.episodes, args.seed)]
    if args.json:
        out = [_public(r) for r in rows]
        print(json.dumps(out[0] if len(out) == 1 else out))
    else:
        print(f"scenario {sc.name}: {args.episodes} episodes × 100 slots, seed {args.seed}")
        print(format_table(rows))
    return 0


def cmd_loss_rates(args) -> int:
    from .calibrate import write_loss_rates

    names = args.scenario or []
    if not names:
        from .paths import SCENARIOS

        paths = sorted(SCENARIOS.glob("*.json"))
    else:
        paths = [scenario_path(n) for n in names]
    table = write_loss_rates([load(p) for p in paths])
    for name, entry in sorted(table.items()):
        print(name, {s: [round(e, 3) for e in E] for s, E in entry["rates"].items()})
    return 0


def cmd_make_scenarios(args) -> int:
    from .calibrate import make_scenarios, write_loss_rates

    made = make_scenarios()
    write_loss_rates(made)
    for sc in made:
        print(f"wrote scenarios/{sc.name}.json (hash {sc.content_hash()[:12]})")
    return 0


def cmd_report(args) -> int:
    from pathlib import Path

    from .report import benchmark_table, calibration_run

    out = Path(args.out)
    if args.what == "calibration":
        doc = calibration_run(out, "python -m sim report calibration")
        for r in doc["rows"]:
            print(f"bad_bias {r['bad_bias']}: Tr(QP) {r['estimation']:.2f}, J {r['J']:.1f}")
    else:
        sc = load(scenario_path(args.scenario))
        cmd = (f"python -m sim report benchmarks --scenario {args.scenario} "
               f"--episodes {args.episodes} --seed {args.seed}")
        benchmark_table(sc, args.episodes, args.seed, out, cmd)
        print((out / f"benchmarks-{sc.name}.md").read_text())
    return 0


def _transport(args, sc):
    from .transports import HttpTransport, InprocTransport, ZenohAuth, ZenohTransport

    if args.transport == "http":
        return HttpTransport(args.url, timeout_s=args.timeout_ms / 1e3, token=args.token)
    if args.transport == "zenoh":
        return ZenohTransport(args.connect, create_url=args.url,
                              lockstep_timeout_s=None if args.pacing else args.timeout_ms / 1e3,
                              token=args.token, auth=ZenohAuth.from_args(args),
                              frames=args.frames, encoding=args.encoding)
    return InprocTransport()


def cmd_run(args) -> int:
    from .faults import Faults

    sc = load(scenario_path(args.scenario))
    try:
        faults = Faults(args.drop, args.duplicate, args.reorder, args.delay, args.delay_ms,
                        seed=args.seed)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    svc = None
    if args.spawn is not None:
        import shutil
        import tempfile

        from .service_proc import ServiceProcess

        state_dir = tempfile.mkdtemp(prefix="wncs-state-")
        svc = ServiceProcess(args.spawn, ["--state-dir", state_dir, "--state-every",
                                          str(args.state_every)])
        try:
            svc.start()
        except BaseException as e:  # not started, or stopped by a signal while starting
            shutil.rmtree(state_dir, ignore_errors=True)
            if not isinstance(e, RuntimeError):
                raise
            print(f"error: cannot start the service: {e}", file=sys.stderr)
            return 1
        args.url = svc.url
    elif args.restart_at is not None:
        print("error: --restart-at needs --spawn PORT (the harness restarts its own service)",
              file=sys.stderr)
        return 2
    try:
        return _run(args, sc, faults, svc)
    finally:
        if svc is not None:
            svc.stop()
            shutil.rmtree(state_dir, ignore_errors=True)  # the run's own: nothing to keep


def _run(args, sc, faults, svc) -> int:
    from .harness import Harness, summary
    from .transports import TransportError

    try:
        tr = _transport(args, sc)
    except (ValueError, TransportError) as e:  # zenoh options that cannot work, no session
        print(f"error: {e}", file=sys.stderr)
        return 2 if isinstance(e, ValueError) else 1
    h = Harness(sc, tr, n_plants=args.plants, seed=args.seed, slot_ms=args.slot_ms,
                pacing=args.pacing, faults=faults)
    h.service, h.restart_at = svc, args.restart_at
    spec = {"scenario": args.scenario, "policy": args.policy, "seed": args.seed,
            "slot_ms": args.slot_ms}
    if args.model:
        spec["model"] = args.model
    try:
        for pid in h.ids:
            if args.transport == "zenoh":
                tr.create(pid, spec, sc.M, sc.N)
            else:
                tr.create(pid, spec)
    except Exception as e:  # the service is down or refused the plant
        print(f"error: cannot create the plants: {e}", file=sys.stderr)
        tr.close()
        return 1
    runs = h.run(args.slots)
    tr.close()
    rep = summary(runs, args.slots, h.dropped, h.dropped_note)
    if args.transport == "zenoh":
        rep.update({"frames": args.frames, "encoding": args.encoding})
    rep.update({"transport": args.transport, "policy": args.policy, "scenario": sc.name,
                "seed": args.seed, "slot_ms": args.slot_ms, "faults": faults.counts,
                "events": h.events})
    if args.plot:
        from .plots import plot_run

        plot_run(runs, args.plot, args.slot_ms)
    if args.json:
        print(json.dumps(rep))
    else:
        lat = rep["latency_ms"]
        how = args.transport
        if args.transport == "zenoh":
            how += (f" ({args.frames}, {args.encoding})" if args.frames == "aggregated"
                    else f" ({args.frames})")
        print(f"{how}: {rep['plants']} plant(s) × {args.slots} slots, policy "
              f"{args.policy}, seed {args.seed}")
        print(f"  J_true {_fmt(rep['J_true'])}   J_est {_fmt(rep['J_est'])}")
        if lat["p50"] is not None:
            print(f"  latency ms: p50 {lat['p50']:.3f}  p95 {lat['p95']:.3f}  "
                  f"p99 {lat['p99']:.3f}  max {lat['max']:.3f}")
        print(f"  deadline misses {rep['deadline_misses']}, missed slots {rep['missed_slots']}, "
              f"fallback replies {rep['fallbacks']}")
        if rep["dropped"] is None:
            print(f"  dropped by the service: not known, {rep['dropped_note']}")
        else:
            why = ", ".join(f"{k} {v}" for k, v in rep["dropped_by_reason"].items())
            print(f"  dropped by the service {rep['dropped']}" + (f" ({why})" if why else ""))
        if faults.active:
            print("  faults injected: " + ", ".join(f"{k} {v}" for k, v in
                                                    faults.counts.items()))
        for e in h.events:
            print(f"  {e}")
        for e in rep["errors"][:10]:
            print(f"  {e}")
    # a deliberate restart costs a slot or two; anything else unanswered is a failure
    allowed = 5 if args.restart_at is not None else 0
    return 1 if rep["missed_slots"] > allowed else 0


def cmd_load(args) -> int:
    from .load import ramp
    from .transports import ZenohAuth

    path = str(scenario_path(args.scenario))
    load(path)  # refuse a bad scenario before any traffic
    res = ramp(args.url, path, args.policy, args.seed, args.slots, args.slot_ms, args.start,
               args.step, args.max_plants, args.workers, args.service_pid, args.token,
               args.budget_s, log=(lambda *_: None) if args.json else print,
               connect=args.connect if args.transport == "zenoh" else None,
               rerun_stalled=args.rerun_stalled, min_steps=args.min_steps,
               zenoh_auth=ZenohAuth.from_args(args), frames=args.frames,
               encoding=args.encoding)
    res.update({"transport": args.transport, "slot_ms": args.slot_ms, "policy": args.policy,
                "scenario": args.scenario})
    if args.transport == "zenoh":
        res.update({"frames": args.frames, "encoding": args.encoding})
    if args.out:
        from .load import write_report

        write_report(res, args.out, "python -m sim " + " ".join(
            a for a in (argv_of_load(args)) if a))
    if args.json:
        print(json.dumps(res))
    else:
        print(f"capacity: {res['capacity']} plants at {args.slot_ms} ms slots over "
              f"{args.transport}" + (" (the time budget ended the ramp: a lower bound)"
                                     if res["ended"] == "budget" else ""))
    return 0


def argv_of_load(args) -> list[str]:
    """The load command line as run (for the report), without the machine-specific pid."""
    out = ["load", f"--transport {args.transport}", f"--url {args.url}"]
    if args.transport == "zenoh":
        out.append(f"--connect {args.connect}")
        out.append(f"--frames {args.frames}")
        if args.frames == "aggregated":
            out.append(f"--encoding {args.encoding}")
        out += [f"--zenoh-{f} {getattr(args, 'zenoh_' + f)}"
                for f in ("credentials", "ca", "cert", "key", "config")
                if getattr(args, "zenoh_" + f, None)]
    out += [f"--scenario {args.scenario}", f"--policy {args.policy}", f"--slots {args.slots}",
            f"--min-steps {args.min_steps}", f"--budget-s {args.budget_s:g}",
            f"--slot-ms {args.slot_ms}", f"--start {args.start}", f"--step {args.step}",
            f"--max-plants {args.max_plants}", f"--workers {args.workers}"]
    if not args.rerun_stalled:
        out.append("--no-rerun-stalled")
    if args.service_pid is not None:
        out.append("--service-pid PID")
    out.append(f"--out {args.out}")
    return out


def cmd_demo(args) -> int:
    from .demo import main as demo
    from .transports import ZenohAuth

    try:
        return demo(args.scenario, args.slots, args.slot_ms, args.seed,
                    auth=ZenohAuth.from_args(args), frames=args.frames,
                    encoding=args.encoding)
    except ValueError as e:  # zenoh options that cannot work
        print(f"error: {e}", file=sys.stderr)
        return 2


def main(argv=None) -> int:
    from .transports import add_frames_options, add_zenoh_options

    ap = argparse.ArgumentParser(prog="python -m sim", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    ev = sub.add_parser("evaluate", help="J and its parts for one policy (SPEC §2 metric)")
    ev.add_argument("--scenario", default="L5-N5-M5", help="scenario file or shipped name")
    ev.add_argument("--policy", required=True,
                    help=f"a policy name, an .onnx actor, or 'all' ({', '.join(policy_names())})")
    ev.add_argument("--episodes", type=int, default=100)
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    ev.set_defaults(fn=cmd_evaluate)
    lr = sub.add_parser("loss-rates", help="estimate and store actuator loss rates")
    lr.add_argument("--scenario", action="append", help="scenario (repeatable; default all)")
    lr.set_defaults(fn=cmd_loss_rates)
    ms = sub.add_parser("make-scenarios", help="regenerate the shipped, calibrated scenarios")
    ms.set_defaults(fn=cmd_make_scenarios)
    rp = sub.add_parser("report", help="write result tables to docs/results/")
    rp.add_argument("what", choices=["benchmarks", "calibration"])
    rp.add_argument("--scenario", default="L5-N5-M5")
    rp.add_argument("--episodes", type=int, default=100)
    rp.add_argument("--seed", type=int, default=0)
    rp.add_argument("--out", default="docs/results")
    rp.set_defaults(fn=cmd_report)
    rn = sub.add_parser("run", help="drive a running service in real time")
    rn.add_argument("--transport", choices=["inproc", "http", "zenoh"], default="http")
    rn.add_argument("--url", default="http://127.0.0.1:8000",
                    help="service HTTP address (zenoh: used to create the plants)")
    rn.add_argument("--connect", default="tcp/127.0.0.1:7447", help="zenoh endpoint")
    rn.add_argument("--token", default=None, help="bearer token of the service")
    rn.add_argument("--scenario", default="L5-N5-M5")
    rn.add_argument("--policy", default="gca")
    rn.add_argument("--model", default=None, help="model file name for the plants")
    rn.add_argument("--plants", type=int, default=1)
    rn.add_argument("--slots", type=int, default=1000)
    rn.add_argument("--slot-ms", type=float, default=10.0)
    rn.add_argument("--timeout-ms", type=float, default=2000.0,
                    help="give up on a reply after this long (lock-step)")
    rn.add_argument("--seed", type=int, default=0)
    rn.add_argument("--no-pacing", dest="pacing", action="store_false",
                    help="run slots back to back instead of at --slot-ms")
    rn.add_argument("--plot", default=None, help="write a PNG of state norm, cost, latency")
    rn.add_argument("--json", action="store_true")
    rn.add_argument("--drop", type=float, default=0.0, help="drop this fraction of packets")
    rn.add_argument("--duplicate", type=float, default=0.0, help="send this fraction twice")
    rn.add_argument("--reorder", type=float, default=0.0, help="shuffle this fraction of slots")
    rn.add_argument("--delay", type=float, default=0.0, help="delay this fraction of steps")
    rn.add_argument("--delay-ms", type=float, default=20.0)
    rn.add_argument("--spawn", type=int, default=None, metavar="PORT",
                    help="start the service on this loopback port (and stop it after)")
    rn.add_argument("--state-every", type=int, default=10,
                    help="with --spawn: the service persists state every S slots")
    rn.add_argument("--restart-at", type=int, default=None, metavar="SLOT",
                    help="with --spawn: kill -9 the service before this slot and restart it")
    add_frames_options(rn)
    add_zenoh_options(rn)
    rn.set_defaults(fn=cmd_run)
    ld = sub.add_parser("load", help="ramp plants until deadline misses pass 0.1 %%")
    ld.add_argument("--transport", choices=["http", "zenoh"], default="http")
    ld.add_argument("--url", default="http://127.0.0.1:8000")
    ld.add_argument("--token", default=None)
    ld.add_argument("--connect", default="tcp/127.0.0.1:7447", help="zenoh endpoint")
    ld.add_argument("--scenario", default="L5-N5-M5")
    ld.add_argument("--policy", default="gca")
    ld.add_argument("--seed", type=int, default=0)
    ld.add_argument("--slots", type=int, default=300, help="slots per stage, at least")
    ld.add_argument("--min-steps", type=int, default=10_000,
                    help="plant-slots per stage, at least: a stage of n plants runs "
                    "max(--slots, min-steps / n) slots, so that 0.1 %% is ten late replies")
    ld.add_argument("--slot-ms", type=float, default=10.0)
    ld.add_argument("--start", type=int, default=5)
    ld.add_argument("--step", type=int, default=5)
    ld.add_argument("--max-plants", type=int, default=200)
    ld.add_argument("--workers", type=int, default=2, help="load-generator processes")
    ld.add_argument("--service-pid", type=int, default=None, help="to report the service CPU")
    ld.add_argument("--budget-s", type=float, default=300.0, help="stop ramping after this")
    ld.add_argument("--rerun-stalled", action=argparse.BooleanOptionalAction, default=True,
                    help="run a stage once more when it failed while the machine stalled "
                    "every process for at least the slot less the stage's p99, or the "
                    "hypervisor took CPU time (steal) (default: on)")
    ld.add_argument("--json", action="store_true")
    ld.add_argument("--out", default=None, help="write the stages as .md and .json here")
    add_frames_options(ld)
    add_zenoh_options(ld)
    ld.set_defaults(fn=cmd_load)
    dm = sub.add_parser("demo", help="the service driven live over HTTP and zenoh")
    dm.add_argument("--scenario", default="L5-N5-M5")
    dm.add_argument("--slots", type=int, default=1000)
    dm.add_argument("--slot-ms", type=float, default=10.0)
    dm.add_argument("--seed", type=int, default=0)
    add_frames_options(dm)
    add_zenoh_options(dm, service=True)
    dm.set_defaults(fn=cmd_demo)
    from .own_plant import add_parser as add_scenario_parser

    add_scenario_parser(sub)
    from .soak import add_parser as add_soak_parser

    add_soak_parser(sub)
    args = ap.parse_args(argv)
    if getattr(args, "episodes", 1) < 1:
        ap.error("--episodes must be >= 1")
    if getattr(args, "frames", "per-device") == "per-device" \
            and getattr(args, "encoding", "json") != "json":
        ap.error("--encoding binary is for --frames aggregated (per-device messages are JSON)")
    from .service_proc import stopped_on_signals

    try:
        # SIGTERM and SIGHUP unwind as SIGINT does: what a command started (a service,
        # workers, zenoh sessions) is stopped on the way out
        with stopped_on_signals():
            return args.fn(args)
    except (ScenarioError, PolicyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
