"""``python -m service``: serve HTTP (uvicorn or granian) and, when enabled, zenoh.

Flags override the ``WNCS_*`` environment variables (see :mod:`service.config`).
``python -m service router [zenoh flags]`` runs a zenoh router instead, and
``--workers N`` N instances under one (:mod:`service.supervisor`).
"""

from __future__ import annotations

import os

# One BLAS thread unless the operator says otherwise, set before numpy and scipy load
# their OpenBLAS: the slot path's matrices are small, and idle BLAS threads spinning
# after each call took about a quarter of the service's CPU under load.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import logging  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

from pydantic import ValidationError  # noqa: E402

from .config import Settings, get_settings  # noqa: E402


def parse_args(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m service", description=__doc__.splitlines()[0])
    p.add_argument("--host")
    p.add_argument("--port", type=int)
    p.add_argument("--scenario", help="scenario of the default plant (a shipped name)")
    p.add_argument("--policy", help="policy of the default plant (gca or a benchmark name)")
    p.add_argument("--seed", type=int)
    p.add_argument("--model", type=Path, help="ONNX model of the default plant")
    p.add_argument("--slot-ms", type=float, help="slot budget of every plant without its own")
    p.add_argument("--batch", action=argparse.BooleanOptionalAction, default=None,
                   help="step HTTP requests that arrive together in one go (default: on)")
    p.add_argument("--batch-window", type=float, metavar="SHARE",
                   help="how long a step (HTTP, zenoh CSI or uplink) may wait to share a "
                   "batch, as a share of its plant's slot budget (default 0: no wait)")
    p.add_argument("--state-dir", type=Path, help="persist controller state here")
    p.add_argument("--state-every", type=int, help="write state every S slots")
    p.add_argument("--token", help="bearer token for mutating endpoints")
    p.add_argument("--zenoh", action="store_true", default=None, help="enable the zenoh front")
    p.add_argument("--mode", choices=["peer", "client"], help="zenoh mode")
    p.add_argument("--listen", action="append", help="zenoh listen endpoint (repeatable)")
    p.add_argument("--connect", action="append", help="zenoh connect endpoint (repeatable)")
    p.add_argument("--config", type=Path, help="zenoh JSON5 config file")
    p.add_argument("--zenoh-listen", dest="listen", action="append", help="alias of --listen")
    z = p.add_argument_group("zenoh security (files only: no secret on the command line)")
    z.add_argument("--zenoh-users", type=Path, metavar="FILE",
                   help="peers allowed to connect, one 'user:password' a line")
    z.add_argument("--zenoh-credentials", type=Path, metavar="FILE",
                   help="this service's own 'user:password', for nodes it connects to")
    z.add_argument("--zenoh-ca", type=Path, metavar="FILE", help="CA certificate (PEM)")
    z.add_argument("--zenoh-cert", type=Path, metavar="FILE",
                   help="this service's TLS certificate (PEM), for tls/ endpoints")
    z.add_argument("--zenoh-key", type=Path, metavar="FILE", help="its private key (PEM)")
    z.add_argument("--zenoh-mtls", action=argparse.BooleanOptionalAction, default=None,
                   help="require peers' certificates signed by --zenoh-ca (mutual TLS)")
    z.add_argument("--zenoh-acl", type=Path, metavar="FILE",
                   help="JSON5 file with zenoh's access_control block")
    z.add_argument("--zenoh-insecure", action="store_true", default=None,
                   help="start even though zenoh takes unauthenticated peers while the "
                   "HTTP token is set (a warning is logged)")
    p.add_argument("--server", choices=["uvicorn", "granian"], help="HTTP server")
    c = p.add_argument_group("scale-out (docs/service.md, Scale-out)")
    c.add_argument("--instance", help="this instance's name")
    c.add_argument("--instances", help="every instance's name, comma-separated: the plants "
                   "are sharded over them")
    c.add_argument("--assign", action="append", metavar="PLANT=INSTANCE",
                   help="serve PLANT on INSTANCE, whatever the hash rule says (repeatable)")
    c.add_argument("--url", help="this instance's HTTP address as the others reach it")
    c.add_argument("--standby-for", metavar="INSTANCE[,INSTANCE]", help="stand by for these "
                   "instances' plants: keep their snapshots, take a plant over when its "
                   "owner's token vanishes; with --workers: 'next' (worker i for worker "
                   "i+1 mod N) or WORKER=WORKER pairs, the first standing by for the second")
    c.add_argument("--workers", type=int, default=1, metavar="N",
                   help="run N instances on this machine under one zenoh router, HTTP on "
                   "--port, --port + 1, ...")
    p.add_argument("--log-level")
    a = p.parse_args(argv)
    if a.workers < 1:
        p.error("--workers: at least 1")
    assign = None
    if a.assign:
        pairs = [x.partition("=") for x in a.assign]
        if any(not sep or not k or not v for k, sep, v in pairs):
            p.error("--assign takes PLANT=INSTANCE")
        assign = {k: v for k, _, v in pairs}
    top = {k: v for k, v in {
        "host": a.host, "port": a.port, "scenario": a.scenario, "policy": a.policy,
        "seed": a.seed, "log_level": a.log_level, "server": a.server,
    }.items() if v is not None}
    groups = {
        "model": {"path": a.model},
        "slot": {"slot_ms": a.slot_ms, "batch": a.batch, "batch_window": a.batch_window},
        "state": {"dir": a.state_dir, "every": a.state_every},
        "security": {"token": a.token},
        "zenoh": {"enabled": True if (a.zenoh or a.listen or a.connect) else None,
                  "mode": a.mode, "listen": a.listen, "connect": a.connect, "config": a.config,
                  "users": a.zenoh_users, "credentials": a.zenoh_credentials,
                  "tls_ca": a.zenoh_ca, "tls_cert": a.zenoh_cert, "tls_key": a.zenoh_key,
                  "mtls": a.zenoh_mtls, "acl": a.zenoh_acl, "insecure": a.zenoh_insecure},
        "cluster": {"instance": a.instance, "assign": assign, "url": a.url,
                    "standby_for": None if a.standby_for is None else
                    [x.strip() for x in a.standby_for.split(",") if x.strip()],
                    "instances": None if a.instances is None else
                    [x.strip() for x in a.instances.split(",") if x.strip()]},
    }
    for g, vals in groups.items():
        vals = {k: v for k, v in vals.items() if v is not None}
        if vals:
            top[g] = vals
    return top


def settings_from(argv=None) -> Settings:
    """Environment first, flags over it (nested groups merged field by field)."""
    base = Settings()
    over = parse_args(argv)
    data = base.model_dump()
    for k, v in over.items():
        if isinstance(v, dict):
            data[k] = {**data[k], **v}
        else:
            data[k] = v
    for k in ("token", "read_token"):
        v = data["security"][k]
        if v is not None and not isinstance(v, str):
            data["security"][k] = getattr(base.security, k).get_secret_value()
    return Settings.model_validate(data)


def setting_errors(e: ValidationError) -> list[str]:
    """Each error of a :class:`Settings` validation as one line naming its environment
    variable (``slot.batch_window``: ``WNCS_SLOT__BATCH_WINDOW``), which the flags set too."""
    out = []
    for err in e.errors():
        loc = [str(p) for p in err.get("loc", ()) if not isinstance(p, int)]
        var = "WNCS_" + "__".join(p.upper() for p in loc) if loc else "a setting"
        got = err.get("input")
        shown = "" if isinstance(got, dict) or got is None else f" (got {str(got)[:80]!r})"
        out.append(f"{var}: {err.get('msg', 'invalid')}{shown}")
    return out


def serve(app, settings: Settings) -> None:
    """Serve the ASGI ``app`` on ``settings.server`` in this process until SIGTERM or SIGINT
    (lifespan on, no access log, one event loop; ``benchmarks/`` runs its reference app
    through here so that both see the same server settings)."""
    if settings.server == "granian":
        _serve_granian(app, settings)
        return
    import uvicorn

    # no X-Forwarded-* handling: nothing here reads the client's address, and the
    # middleware would cost every step request its pass over the headers
    config = uvicorn.Config(app, host=settings.host, port=settings.port,
                            log_level=settings.log_level, access_log=False, lifespan="on",
                            proxy_headers=False)
    server = _server_once_a_second(uvicorn.Server)(config)
    try:
        server.run()
    except KeyboardInterrupt:
        pass
    if not server.started:  # as uvicorn.run ends a failed start
        sys.exit(3)


def _server_once_a_second(base):
    """uvicorn's server with its housekeeping (the Date header, the exit flag) once a
    second instead of ten times: each tick woke the loop for about 170 µs of CPU, 1.7 ms a
    second of an idle instance (benchmarks/scale_out.py's idle figure). A SIGTERM is then
    acted on within a second."""
    import asyncio

    class Server(base):
        async def main_loop(self) -> None:
            counter = 0
            should_exit = await self.on_tick(counter)
            while not should_exit:
                counter = (counter + 10) % 864000  # its Date header: every 10 counts
                await asyncio.sleep(1.0)
                should_exit = await self.on_tick(counter)

    return Server


def _serve_granian(app, settings: Settings) -> None:
    # granian's embedded server: the app runs on this process's own event loop, as under
    # uvicorn (its default server forks worker processes, which a SIGKILL of the parent
    # would leave serving)
    import asyncio
    import signal

    from granian.constants import HTTPModes, Interfaces
    from granian.log import LogLevels
    from granian.server.embed import Server

    level = settings.log_level.lower()
    server = Server(app, address=settings.host, port=settings.port, interface=Interfaces.ASGI,
                    http=HTTPModes.http1, websockets=False, runtime_threads=1,
                    log_level=LogLevels(level if level in LogLevels.__members__ else "info"),
                    log_access=False)

    async def run():
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, server.stop)
        await server.serve()

    try:
        import uvloop
    except ImportError:
        asyncio.run(run())
    else:
        uvloop.run(run())


def _workers(argv) -> int:
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--workers", type=int, default=1)
    return p.parse_known_args(argv)[0].workers


def _state_dir_unusable(directory) -> str | None:
    """Why the state directory cannot take a snapshot (made when missing, written to once),
    or None. At start a refusal is one line; later the writer counts failures and retries."""
    if not directory:
        return None
    path = Path(directory)
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".probe-"):
            pass
    except OSError as e:
        return (f"state directory {str(path)!r} is not usable ({e.strerror or e}): give one "
                "this process can write (--state-dir, WNCS_STATE__DIR), or none")
    return None


def main(argv=None) -> int:
    from .app import create_app
    from .cluster import Cluster, ClusterError

    argv = sys.argv[1:] if argv is None else list(argv)
    router = bool(argv) and argv[0] == "router"
    if router:
        argv = argv[1:]
    workers = _workers(argv)
    standby = None
    if workers > 1:  # the workers' standby rule, not this process's setting
        from .supervisor import take_standby

        argv, standby = take_standby(argv)
    try:
        settings = settings_from(argv)
    except ValidationError as e:
        # one line a setting at fault, named by its variable, no trace
        for line in setting_errors(e):
            print(f"error: {line}", file=sys.stderr)
        return 2
    logging.basicConfig(level=settings.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if router or workers > 1:
        from . import supervisor
        from .zenoh_security import ZenohSecurityError

        if workers > 1 and settings.cluster.instances:
            print("error: --workers names its own instances (INSTANCE-0 … INSTANCE-N-1): "
                  "leave out --instances (WNCS_CLUSTER__INSTANCES)", file=sys.stderr)
            return 2
        try:
            if router:
                return supervisor.run_router(settings)
            return supervisor.run_workers(settings, argv, workers, standby)
        except (ZenohSecurityError, supervisor.StandbyRuleError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    try:
        Cluster(settings)  # the scale-out settings' start check
    except ClusterError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    reason = _state_dir_unusable(settings.state.dir)
    if reason:
        print(f"error: {reason}", file=sys.stderr)
        return 2
    if settings.zenoh.enabled:
        # the zenoh start check, before anything listens: a refusal is one line, no trace
        from .zenoh_security import ZenohSecurityError, service_config

        try:
            service_config(settings)
        except ZenohSecurityError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    app = create_app()
    app.dependency_overrides[get_settings] = lambda: settings
    serve(app, settings)
    return 0


if __name__ == "__main__":
    sys.exit(main())
