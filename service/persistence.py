"""Controller state that survives restarts: one JSON file per plant in a state directory.

Files are written atomically (temporary file in the same directory, fsync,
rename, fsync of the directory), so a ``kill -9`` at any moment leaves either
the previous file or the new one, never a torn one. Snapshots are taken on the
event loop (consistent with the controller) and written by one background
thread. The slot path waits for the disk only when that writer lags: the step
after a snapshot waits until the snapshot is durable, so a ``kill -9`` loses at
most ``every`` slots at any stepping rate (at the slot period the write has long
finished and nothing waits).
"""

from __future__ import annotations

import json
import logging
import os
import queue
import threading
from pathlib import Path

log = logging.getLogger("service.persistence")
WAIT_S = 5.0  # longest wait for a lagging write before the slot goes on without it


def atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class StateStore:
    """Writes plant snapshots every ``every`` stepped slots and on shutdown."""

    def __init__(self, directory: Path, every: int, metrics=None):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.every = every
        self.metrics = metrics
        self._since: dict[str, int] = {}
        self._pending: dict[str, threading.Event] = {}  # last queued snapshot per plant
        self._q: queue.Queue = queue.Queue()
        self._thread = threading.Thread(target=self._writer, name="state-writer", daemon=True)
        self._thread.start()

    def path(self, plant_id: str) -> Path:
        return self.dir / f"{plant_id}.json"

    def _write(self, snap: dict) -> None:
        try:
            atomic_write(self.path(snap["plant"]), json.dumps(snap).encode())
            if self.metrics is not None:
                self.metrics.state_writes.labels("ok").inc()
        except OSError as e:
            log.error("cannot write state of plant %s: %s", snap.get("plant"), e)
            if self.metrics is not None:
                self.metrics.state_writes.labels("error").inc()

    def _writer(self):
        while True:
            item = self._q.get()
            if item is None:
                return
            snap, done = item
            try:
                self._write(snap)
            finally:
                done.set()

    def _queue(self, ctl) -> None:
        done = threading.Event()
        self._pending[ctl.id] = done
        self._q.put((ctl.snapshot(), done))

    def _wait_durable(self, plant_id: str) -> None:
        """Block until the plant's last queued snapshot is on disk (normally long done)."""
        done = self._pending.get(plant_id)
        if done is not None and not done.wait(WAIT_S):
            log.warning("state writer is %.0f s behind for plant %s", WAIT_S, plant_id)
            if self.metrics is not None:
                self.metrics.state_writes.labels("late").inc()

    def stepped(self, ctl) -> None:
        """Called after every stepped slot, before its reply; queues a snapshot every
        ``every`` slots, and first makes sure the previous one is durable."""
        self._wait_durable(ctl.id)
        n = self._since.get(ctl.id, 0) + 1
        if n >= self.every:
            self._queue(ctl)
            n = 0
        self._since[ctl.id] = n

    def save(self, ctl) -> None:
        """Queue a snapshot now (after create, reset)."""
        self._wait_durable(ctl.id)
        self._since[ctl.id] = 0
        self._queue(ctl)

    def forget(self, plant_id: str) -> None:
        """A deleted plant: its queued snapshots written first, then its file removed, so
        that no restart brings it back."""
        self._wait_durable(plant_id)
        self._pending.pop(plant_id, None)
        self._since.pop(plant_id, None)
        try:
            self.path(plant_id).unlink(missing_ok=True)
        except OSError as e:
            log.error("cannot remove the state file of deleted plant %s: %s", plant_id, e)

    def save_all_now(self, controllers) -> None:
        """Drain the queue and write every plant synchronously (graceful shutdown)."""
        self.close()
        for ctl in controllers:
            self._write(ctl.snapshot())

    def close(self) -> None:
        if self._thread.is_alive():
            self._q.put(None)
            self._thread.join(timeout=10)

    def load_all(self) -> list[dict]:
        """Every readable snapshot; unreadable files are logged and skipped."""
        out = []
        for p in sorted(self.dir.glob("*.json")):
            try:
                snap = json.loads(p.read_text())
                if not isinstance(snap, dict) or "plant" not in snap or "state" not in snap:
                    raise ValueError("not a plant snapshot")
                out.append(snap)
            except (OSError, ValueError) as e:
                log.error("skipping unreadable state file %s: %s", p.name, e)
        return out
