"""Controller state that survives restarts: one JSON file per plant in a state directory.

Files are written atomically (temporary file in the same directory, fsync,
rename, fsync of the directory), so a ``kill -9`` at any moment leaves either
the previous file or the new one, never a torn one. Snapshots are taken on the
event loop (consistent with the controller) and written by one background
thread. The slot path waits for the disk only when that writer lags: the step
after a snapshot waits until the snapshot is durable, so a ``kill -9`` loses at
most ``every`` slots at any stepping rate (at the slot period the write has long
finished and nothing waits).

The disk may fail; the plants do not wait for it. A write that fails (a full disk, a
directory gone, unwritable or turned into a file) is counted
(``wncs_state_writes_total{result="error"}``), logged once per run of failures (and once
more when writes succeed again), its temporary file removed, and its snapshot kept to be
tried again every :data:`RETRY_S` until it, or a newer one of its plant, is written: the
files catch up by themselves when the disk comes back (a directory that went is made
again). Only the newest unwritten snapshot of a plant is kept, so a writer that cannot
keep up holds one snapshot a plant, not a queue. A wait for a lagging writer that runs
out (:data:`WAIT_S`, counted ``late``) is not repeated until the writer has caught up:
a hung disk costs the slots one wait, not one a slot.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from pathlib import Path

log = logging.getLogger("service.persistence")
WAIT_S = 5.0  # longest wait for a lagging write before the slot goes on without it
RETRY_S = 1.0  # a failed snapshot is written again this long after the last failure


def atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:  # a full disk must not keep the half-written file
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise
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
        # what a snapshot carries beside the controller's own (scale-out: its epoch, owner)
        self.annotate = lambda snap: snap
        self._since: dict[str, int] = {}
        self._pending: dict[str, threading.Event] = {}  # last queued snapshot per plant (loop)
        self._lagging = False  # a wait ran out: none again until the writer catches up (loop)
        self._cv = threading.Condition()
        # under _cv: the newest unwritten snapshot of each plant and its event; snapshots
        # whose write failed, to be tried again; the plant being written now
        self._todo: dict[str, tuple[dict, threading.Event]] = {}
        self._retry: dict[str, dict] = {}
        self._writing: str | None = None
        self._closed = False
        self._failed = 0  # failed writes of the current run of failures (writer thread)
        self._failed_at = 0.0
        self._thread = threading.Thread(target=self._writer, name="state-writer", daemon=True)
        self._thread.start()

    def path(self, plant_id: str) -> Path:
        return self.dir / f"{plant_id}.json"

    def _count(self, result: str) -> None:
        if self.metrics is not None:
            self.metrics.state_writes.labels(result).inc()

    def _write(self, snap: dict) -> bool:
        """Write one snapshot; False (counted, logged once per run of failures) if not."""
        plant = snap.get("plant")
        try:
            data = json.dumps(snap).encode()
            try:
                atomic_write(self.path(plant), data)
            except FileNotFoundError:  # the directory went: make it again, once
                self.dir.mkdir(parents=True, exist_ok=True)
                atomic_write(self.path(plant), data)
        except Exception as e:  # OSError from the disk, or a snapshot that is no JSON
            self._count("error")
            if self._failed == 0:
                log.error("cannot write state of plant %s to %s: %s; the plants step on, "
                          "writes are tried again (logged again when they succeed)",
                          plant, self.dir, e)
            self._failed += 1
            self._failed_at = time.monotonic()
            return False
        self._count("ok")
        self._failed_at = 0.0  # the disk is back: what failed is tried again at once
        if self._failed:
            log.warning("state writes to %s succeed again, after %d failed", self.dir,
                        self._failed)
            self._failed = 0
        return True

    def _next(self):
        """(plant, snapshot, event or None) to write next, or None once closed; waits."""
        with self._cv:
            while True:
                if self._todo:
                    plant = next(iter(self._todo))
                    snap, done = self._todo.pop(plant)
                    self._retry.pop(plant, None)
                    self._writing = plant
                    return plant, snap, done
                if self._closed:
                    return None
                if self._retry:
                    wait = self._failed_at + RETRY_S - time.monotonic()
                    if wait <= 0:
                        plant = next(iter(self._retry))
                        self._writing = plant
                        return plant, self._retry.pop(plant), None
                    self._cv.wait(wait)
                else:
                    self._cv.wait()

    def _writer(self):
        while True:
            job = self._next()
            if job is None:
                return
            plant, snap, done = job
            ok = False
            try:
                ok = self._write(snap)
            finally:
                with self._cv:
                    self._writing = None
                    if not ok and plant not in self._todo:  # a newer one supersedes it
                        self._retry[plant] = snap
                    self._cv.notify_all()
                if done is not None:
                    done.set()

    def _queue(self, ctl) -> None:
        try:
            snap = self.annotate(ctl.snapshot())
        except Exception:  # a snapshot that cannot be taken must not cost the slot's reply
            log.exception("cannot take the state snapshot of plant %s", ctl.id)
            self._count("error")
            return
        done = threading.Event()
        self._pending[ctl.id] = done
        with self._cv:
            old = self._todo.pop(ctl.id, None)
            self._todo[ctl.id] = (snap, done)
            self._cv.notify_all()
        if old is not None:  # not written: this one replaces it
            self._count("superseded")
            old[1].set()

    def _wait_durable(self, plant_id: str) -> None:
        """Block until the plant's last queued snapshot is on disk (normally long done)."""
        done = self._pending.get(plant_id)
        if done is None or done.is_set():
            self._lagging = False
            return
        if self._lagging:  # the writer is behind and a wait ran out: the slots go on
            return
        if not done.wait(WAIT_S):
            self._lagging = True
            log.warning("state writer is %.0f s behind for plant %s; the slots stop "
                        "waiting for it until it has caught up", WAIT_S, plant_id)
            self._count("late")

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
        """A deleted plant: nothing of it is written any more (what was queued is dropped,
        a write under way finished), then its file removed, so that no restart brings it
        back."""
        self._pending.pop(plant_id, None)
        self._since.pop(plant_id, None)
        with self._cv:
            end = time.monotonic() + WAIT_S
            while self._writing == plant_id and time.monotonic() < end:
                self._cv.wait(end - time.monotonic())
            old = self._todo.pop(plant_id, None)
            self._retry.pop(plant_id, None)  # after the write under way: it may put it back
        if old is not None:
            old[1].set()
        try:
            self.path(plant_id).unlink(missing_ok=True)
        except OSError as e:
            log.error("cannot remove the state file of deleted plant %s: %s", plant_id, e)

    def flush(self, timeout_s: float = WAIT_S) -> bool:
        """Wait until every queued snapshot has been written or has failed (failed ones
        stay to be tried again); False if ``timeout_s`` ran out first."""
        end = time.monotonic() + timeout_s
        with self._cv:
            while self._todo or self._writing is not None:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
        return True

    def save_all_now(self, controllers) -> None:
        """Drain the queue and write every plant synchronously (graceful shutdown)."""
        self.close()
        for ctl in controllers:
            try:
                snap = self.annotate(ctl.snapshot())
            except Exception:
                log.exception("cannot take the state snapshot of plant %s", ctl.id)
                continue
            self._write(snap)

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        if self._thread.is_alive():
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
