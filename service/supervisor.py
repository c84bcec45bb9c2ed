"""``python -m service router`` and ``python -m service --workers N``.

The router is a zenoh session in router mode with the service's zenoh settings (listen
and connect endpoints, user/password, TLS, access control): the node that instances
and devices join. ``--workers N`` starts that router and N single-loop service
processes under it, each an instance owning a shard of the plants (docs/service.md,
Scale-out), each standing by for the workers its ``--standby-for`` rule names; the one
command stops them all. Imports nothing of the simulator.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time

from .config import Settings
from .zenoh_security import posture, service_config

log = logging.getLogger("service.supervisor")

STOP_GRACE_S = 30.0  # a worker writes every plant's state on SIGTERM; then SIGKILL
RESTART_S = 5.0  # a worker that has a standby, gone, is started again (at most this often)


def router_config(settings: Settings, extra_listen=()):
    """The zenoh config of a router with ``settings``' zenoh group, and its warnings.

    The start check of the service (an HTTP token beside an open zenoh) does not apply:
    a router has no HTTP. A router that takes peers nobody authenticated is warned of."""
    import zenoh  # noqa: F401 - the binding, loaded where the router runs

    z = settings.zenoh.model_copy(update={"listen": [*settings.zenoh.listen, *extra_listen]})
    conf, _ = service_config(settings.model_copy(update={
        "zenoh": z, "security": settings.security.model_copy(update={"token": None})}))
    conf.insert_json5("mode", json.dumps("router"))
    without_shm(conf, z.config)
    if not z.listen:
        conf.insert_json5("listen/endpoints", json.dumps(["tcp/[::]:7447"]))
    p = posture(conf)
    warnings = []
    if p["open_listen"]:
        warnings.append(f"the router accepts sessions without authentication on "
                        f"{p['open_listen'][0]} (WNCS_ZENOH__USERS, WNCS_ZENOH__MTLS)")
    return conf, warnings


def without_shm(conf, config_file=None) -> None:
    """zenoh's shared-memory transport off, unless the operator's config file names it.
    The fronts put plain bytes, which never go through it, and on a session with a link
    it wakes zenoh's net thread 20 times a second (about 0.9 ms of CPU a second, a third
    of an idle instance's; eclipse-zenoh 1.x, measured by benchmarks/scale_out.py's idle
    figure)."""
    if config_file is not None:
        try:
            if "shared_memory" in open(config_file, encoding="utf-8").read():
                return
        except OSError:  # service_config has read it, or refused to start already
            pass
    conf.insert_json5("transport/shared_memory/enabled", "false")


def _stop_event() -> threading.Event:
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def run_router(settings: Settings) -> int:
    """Serve as a zenoh router until SIGTERM or SIGINT."""
    import zenoh

    conf, warnings = router_config(settings)
    for w in warnings:
        log.warning("%s", w)
    zenoh.try_init_log_from_env()
    stop = _stop_event()
    session = zenoh.open(conf)
    log.info("zenoh router up (listen %s, connect %s)", settings.zenoh.listen or
             ["tcp/[::]:7447"], settings.zenoh.connect)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    log.info("zenoh router stopped")
    return 0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


STANDBY_FLAG = "--standby-for"
STANDBY_ENV = "WNCS_CLUSTER__STANDBY_FOR"
# flags the supervisor sets for each worker itself (with the number of values they take)
_OWN_FLAGS = {"--workers": 1, "--port": 1, "--listen": 1, "--zenoh-listen": 1,
              "--connect": 1, "--mode": 1, "--zenoh": 0, "--instance": 1, "--instances": 1,
              "--url": 1, STANDBY_FLAG: 1}


def worker_argv(argv: list[str]) -> list[str]:
    """``argv`` without the flags that the supervisor sets for each worker."""
    out, skip = [], 0
    for a in argv:
        if skip:
            skip -= 1
            continue
        name = a.split("=", 1)[0]
        if name in _OWN_FLAGS:
            skip = 0 if "=" in a else _OWN_FLAGS[name]
            continue
        out.append(a)
    return out


# Run by each worker before it becomes the service: SIGTERM when the supervisor dies (a
# kill -9 too), and no service at all when it died before that was asked for. An exec
# prelude, not a preexec_fn: the supervisor has zenoh's threads running when it forks.
DIE_WITH_PARENT = (
    "import ctypes, os, signal, sys\n"
    "ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG\n"
    "os.getppid() == int(sys.argv[1]) or sys.exit(1)\n"
    "os.execv(sys.executable, [sys.executable, *sys.argv[2:]])\n")


def _with_parent(args: list[str]) -> list[str]:
    if not sys.platform.startswith("linux"):
        return [sys.executable, *args]
    return [sys.executable, "-c", DIE_WITH_PARENT, str(os.getpid()), *args]


class StandbyRuleError(ValueError):
    """A ``--standby-for`` rule of ``--workers`` that cannot be one; the message says why."""


def take_standby(argv: list[str], environ=None) -> tuple[list[str], str | None]:
    """``argv`` without ``--standby-for``, and its value (else that of
    ``WNCS_CLUSTER__STANDBY_FOR``, taken out of ``environ``): under ``--workers`` it is the
    workers' standby rule (:func:`standby_of`), not a setting of the supervisor."""
    environ = os.environ if environ is None else environ
    out, spec, it = [], None, iter(argv)
    for a in it:
        if a == STANDBY_FLAG:
            spec = next(it, "")
        elif a.startswith(STANDBY_FLAG + "="):
            spec = a.split("=", 1)[1]
        else:
            out.append(a)
    env = environ.pop(STANDBY_ENV, None)
    if spec is None and env is not None:
        try:  # pydantic-settings' form of a list, else the flag's
            val = json.loads(env)
            spec = ",".join(map(str, val)) if isinstance(val, list) else str(val)
        except ValueError:
            spec = env
    return out, spec


def standby_of(spec: str | None, names: list[str]) -> dict[str, list[str]]:
    """Which workers each of ``names`` stands by for. ``next``: worker i for worker
    i + 1 mod N (each worker's plants have one standby, and no two workers stand by for
    each other unless N = 2). Else comma-separated ``A=B`` pairs, A standing by for B,
    each a worker's name or index (``0=1,1=0,2=0``). None or empty: no standby.
    :class:`StandbyRuleError` (naming the fix) for a rule that cannot be one."""
    rule: dict[str, list[str]] = {n: [] for n in names}
    if not spec or not spec.strip():
        return rule
    if spec.strip() == "next":
        if len(names) < 2:
            raise StandbyRuleError("--standby-for next needs --workers 2 or more")
        for i, n in enumerate(names):
            rule[n].append(names[(i + 1) % len(names)])
        return rule

    def worker(x: str) -> str:
        x = x.strip()
        if x.isdigit() and int(x) < len(names):
            return names[int(x)]
        if x in names:
            return x
        raise StandbyRuleError(f"--standby-for {spec!r}: {x!r} is not a worker (an index 0…"
                         f"{len(names) - 1} or a name of {', '.join(names)})")

    for pair in spec.split(","):
        a, sep, b = pair.partition("=")
        if not sep:
            raise StandbyRuleError(f"--standby-for {spec!r} under --workers: 'next', or "
                             "comma-separated WORKER=WORKER pairs (the first stands by for "
                             "the second)")
        a, b = worker(a), worker(b)
        if a == b:
            raise StandbyRuleError(f"--standby-for {spec!r}: worker {a} cannot stand by for itself")
        if b not in rule[a]:
            rule[a].append(b)
    return rule


def run_workers(settings: Settings, argv: list[str], n: int, standby: str | None = None) -> int:
    """Start the router and ``n`` workers (each standing by as ``standby``, the rule of
    :func:`standby_of`, says); stop them all on SIGTERM or SIGINT, or when a worker exits
    by itself. Returns 0 when every worker stopped cleanly (status 0, or the SIGTERM it
    was sent)."""
    import zenoh

    base = settings.cluster.instance
    names = [f"{base}-{i}" for i in range(n)]
    rule = standby_of(standby, names)
    internal = f"tcp/127.0.0.1:{_free_port()}"
    conf, warnings = router_config(settings, extra_listen=[internal])
    for w in warnings:
        log.warning("%s", w)
    zenoh.try_init_log_from_env()
    stop = _stop_event()
    router = zenoh.open(conf)
    env = {**os.environ, "WNCS_ZENOH__LISTEN": "[]", "WNCS_ZENOH__CONNECT": "[]"}
    env.pop("WNCS_CLUSTER__URL", None)  # one address per worker, from its port
    rest = worker_argv(argv)
    procs: list[subprocess.Popen] = []
    cmds: list[list[str]] = []
    code = 0
    try:
        for i, name in enumerate(names):
            cmd = _with_parent(["-m", "service", *rest, "--port", str(settings.port + i),
                                "--mode", "client", "--connect", internal, "--instance", name,
                                "--instances", ",".join(names),
                                *([STANDBY_FLAG, ",".join(rule[name])] if rule[name] else [])])
            # their own process group: a terminal's Ctrl-C reaches the supervisor only,
            # which stops the workers once each
            cmds.append(cmd)
            procs.append(subprocess.Popen(cmd, env=env, process_group=0))
            log.info("worker %s: pid %d, HTTP port %d", name, procs[-1].pid,
                     settings.port + i)
        covered = {b for stands in rule.values() for b in stands}
        started = [time.monotonic()] * n
        while not stop.wait(0.2):
            gone = [(i, p.returncode) for i, p in enumerate(procs) if p.poll() is not None]
            if gone and any(names[i] not in covered for i, _ in gone):
                i, rc = next((i, rc) for i, rc in gone if names[i] not in covered)
                log.error("worker %s exited with status %s: stopping the others", names[i], rc)
                code = 1
                break
            for i, rc in gone:  # a worker with a standby: its plants go on there
                if time.monotonic() - started[i] < RESTART_S:
                    continue  # one that dies at once is not restarted more than this often
                log.error("worker %s exited with status %s: its standby takes its plants "
                          "over; started again", names[i], rc)
                started[i] = time.monotonic()
                procs[i] = subprocess.Popen(cmds[i], env=env, process_group=0)
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + STOP_GRACE_S
        for p in procs:
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.error("worker pid %d did not stop in %.0f s: killed", p.pid, STOP_GRACE_S)
                p.kill()
                p.wait()
        router.close()
    # uvicorn, once it has shut down on SIGTERM, ends by the signal it caught
    if code == 0 and any(p.returncode not in (0, -signal.SIGTERM) for p in procs):
        code = 1
    log.info("workers stopped (%s)", ", ".join(f"{n}: {p.returncode}"
                                              for n, p in zip(names, procs, strict=False)))
    return code
