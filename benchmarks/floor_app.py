"""The floor of the paced-device benchmarks: a plain ASGI app on the service's HTTP stack.

It reads a request's body whole, as the service's step path does, and answers every
request with the same reply bytes (``--reply-bytes`` long, of the size of a /step reply
at L5-N5-M5), content type JSON; lifespan supported. It runs through
:func:`service.__main__.serve` and takes that module's ``--host --port --server
--log-level`` flags (and ``WNCS_*`` settings), so it runs on the same server, event
loop and settings as ``python -m service``.

    python -m benchmarks.floor_app --port 8100 [--server uvicorn|granian]
"""

from __future__ import annotations

import argparse
import http.client
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPLY_BYTES = 400
ROOT = Path(__file__).resolve().parents[1]


def floor_app(reply: bytes):
    headers = [(b"content-type", b"application/json"),
               (b"content-length", str(len(reply)).encode())]

    async def app(scope, receive, send):
        if scope["type"] == "lifespan":
            while True:
                msg = await receive()
                if msg["type"] == "lifespan.startup":
                    await send({"type": "lifespan.startup.complete"})
                elif msg["type"] == "lifespan.shutdown":
                    await send({"type": "lifespan.shutdown.complete"})
                    return
        if scope["type"] != "http":
            return
        while True:
            msg = await receive()
            if msg["type"] != "http.request" or not msg.get("more_body", False):
                break
        await send({"type": "http.response.start", "status": 200, "headers": headers})
        await send({"type": "http.response.body", "body": reply})

    return app


def reply_of(n: int) -> bytes:
    """``n`` bytes of a JSON object."""
    pad = max(n - len(b'{"pad":""}'), 0)
    return b'{"pad":"' + b"x" * pad + b'"}'


def main(argv=None) -> int:
    from service.__main__ import serve, settings_from

    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--reply-bytes", type=int, default=REPLY_BYTES)
    a, rest = p.parse_known_args(argv)
    serve(floor_app(reply_of(a.reply_bytes)), settings_from(rest))
    return 0


class FloorProcess:
    """``python -m benchmarks.floor_app`` as a child process, awaited until it answers."""

    def __init__(self, port: int, args: list[str] | None = None, env: dict | None = None):
        self.port = port
        self.args = list(args or [])
        self.env = {**os.environ, **(env or {})}
        self.proc: subprocess.Popen | None = None

    def __enter__(self):
        self._out = tempfile.TemporaryFile()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "benchmarks.floor_app", "--host", "127.0.0.1", "--port",
             str(self.port), *self.args], stdout=self._out, stderr=subprocess.STDOUT,
            env=self.env, cwd=ROOT)
        end = time.monotonic() + 30
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                self._out.seek(0)
                raise RuntimeError(f"the floor app exited: {self._out.read()[-500:]!r}")
            try:
                c = http.client.HTTPConnection("127.0.0.1", self.port, timeout=1.0)
                c.request("GET", "/")
                ok = c.getresponse().status == 200
                c.close()
                if ok:
                    return self
            except (OSError, http.client.HTTPException):
                pass
            time.sleep(0.1)
        self.__exit__()
        raise RuntimeError("the floor app did not answer within 30 s")

    def __exit__(self, *exc):
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._out.close()


if __name__ == "__main__":
    sys.exit(main())
