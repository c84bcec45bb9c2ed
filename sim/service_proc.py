"""Start, stop and restart a service process for the harness (loopback only)."""

from __future__ import annotations

import http.client
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time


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
            [sys.executable, "-m", "service", "--host", "127.0.0.1", "--port", str(self.port),
             *self.args], stdout=log, stderr=subprocess.STDOUT, env=self.env)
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
        self.stop()
        raise RuntimeError(f"the service was not ready within {timeout_s:.0f} s")

    def _last_line(self) -> str:
        """': <the last line the service wrote>' (a refusal says why there), or ''."""
        if self._out is None:
            return ""
        self._out.seek(0)
        lines = self._out.read().decode("utf-8", "replace").strip().splitlines()
        return f": {lines[-1]}" if lines else ""

    def stop(self, kill: bool = False, timeout_s: float = 10.0) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGKILL if kill else signal.SIGTERM)
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()

    def restart(self, kill: bool = True) -> None:
        self.stop(kill=kill)
        self.start()

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()
