"""Start, stop and restart a service process for the harness (loopback only).

A service started here does not outlive what started it, whatever way that ends: a
``finally`` or ``with`` stops it on exceptions, :func:`stopped_on_signals` turns SIGTERM
and SIGHUP into an exception so that those run (the simulator's commands run under it),
an exit hook stops whatever is still running at interpreter exit, and on Linux the
child asks the kernel for SIGTERM when its parent dies (``PR_SET_PDEATHSIG``: a
``kill -9`` of the parent too).
"""

from __future__ import annotations

import atexit
import contextlib
import http.client
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time

from service.supervisor import DIE_WITH_PARENT  # SIGTERM when the parent dies (Linux)


def with_parent(argv: list[str]) -> list[str]:
    """``[sys.executable, *args]`` made to end with this process: on Linux, started from the
    main thread, the child gets SIGTERM when this process dies (the kernel ties the signal
    to the thread that started the child, so only the main thread, which lives as long as
    the process, may ask for it); elsewhere ``argv`` unchanged."""
    if (not sys.platform.startswith("linux") or argv[0] != sys.executable
            or threading.current_thread() is not threading.main_thread()):
        return argv
    return [sys.executable, "-c", DIE_WITH_PARENT, str(os.getpid()), *argv[1:]]


@contextlib.contextmanager
def stopped_on_signals(signals=(signal.SIGTERM, signal.SIGHUP)):
    """Within this block (in the main thread), ``signals`` end the process as SIGINT does:
    by an exception (``SystemExit(128 + signal)``), so that every ``finally`` and ``with``
    on the way out stops what it started. The first of them, or SIGINT, ignores the rest
    until the block is left: a second ``kill`` (or Ctrl-C) does not cut that cleanup
    short (each stop is bounded; SIGKILL still ends it at once)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = (*signals, signal.SIGINT)

    def handler(signum, _frame):
        for s in caught:
            signal.signal(s, signal.SIG_IGN)
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        raise SystemExit(128 + signum)

    old = {s: signal.signal(s, handler) for s in caught}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


_RUNNING: set = set()  # the ServiceProcess objects whose child may still run


@atexit.register
def _stop_running() -> None:
    for svc in list(_RUNNING):
        svc.stop()


def free_port() -> int:
    """A TCP port on the loopback interface that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServiceProcess:
    """``python -m service`` as a child process, with its readiness awaited."""

    def __init__(self, port: int, args: list[str] | None = None, env: dict | None = None,
                 log_path: str | None = None):
        self.port = port
        self.args = list(args or [])
        self.env = {**os.environ, **(env or {})}
        self.log_path = log_path
        self.proc: subprocess.Popen | None = None
        self._out = None  # the output when there is no log file: read to say why a start failed

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout_s: float = 30.0) -> None:
        if self.log_path:
            log = open(self.log_path, "ab")
        else:
            if self._out is not None:
                self._out.close()
            log = self._out = tempfile.TemporaryFile()
        self.proc = subprocess.Popen(
            with_parent([sys.executable, "-m", "service", "--host", "127.0.0.1", "--port",
                         str(self.port), *self.args]),
            stdout=log, stderr=subprocess.STDOUT, env=self.env)
        if self.log_path:
            log.close()  # the child has it
        _RUNNING.add(self)
        try:
            self._await_ready(timeout_s)
        except BaseException:  # not ready, or interrupted while waiting: not left behind
            self.stop()
            raise

    def _await_ready(self, timeout_s: float) -> None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the service exited with status {self.proc.returncode} "
                                   f"before it was ready{self._last_line()}")
            try:
                c = http.client.HTTPConnection("127.0.0.1", self.port, timeout=1.0)
                c.request("GET", "/readyz")
                r = c.getresponse()
                body = json.loads(r.read() or b"{}")
                c.close()
                if r.status == 200 and body.get("ready"):
                    return
            except (OSError, ValueError, http.client.HTTPException):
                pass
            time.sleep(0.1)
        raise RuntimeError(f"the service was not ready within {timeout_s:.0f} s")

    def _last_line(self) -> str:
        """': <the last line the service wrote>' (a refusal says why there), or ''."""
        if self._out is None:
            return ""
        self._out.seek(0)
        lines = self._out.read().decode("utf-8", "replace").strip().splitlines()
        return f": {lines[-1]}" if lines else ""

    def stop(self, kill: bool = False, timeout_s: float = 10.0) -> None:
        """SIGTERM (the service saves its state and exits), SIGKILL after ``timeout_s``;
        ``kill``: SIGKILL at once."""
        if self.proc is None or self.proc.poll() is not None:
            _RUNNING.discard(self)
            return
        self.proc.send_signal(signal.SIGKILL if kill else signal.SIGTERM)
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        _RUNNING.discard(self)

    def restart(self, kill: bool = True) -> None:
        self.stop(kill=kill)
        self.start()

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()
