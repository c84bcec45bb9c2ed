"""The zenoh front's batch window (``slot.batch_window``, ZenohFront._gather): the slot
task waits for the slot-closing messages (CSI, uplinks) of the other active plants, so
that one actor run serves them; a lone plant, or a burst that is complete, never waits
out the window. No session: the callbacks' hand-over is called directly."""

from __future__ import annotations

import asyncio
import threading
import time
import types

import pytest

from service import zenoh_front
from service.config import ZenohSettings
from service.zenoh_front import ZenohFront


def _front(share: float, budgets: dict[str, float]):
    """A front over plants of the given slot budgets (ms); its drain records each batch of
    items it is handed (the plants of the slot-closing samples, in order)."""
    plants = {pid: types.SimpleNamespace(slot_ms=ms) for pid, ms in budgets.items()}
    svc = types.SimpleNamespace(
        settings=types.SimpleNamespace(slot=types.SimpleNamespace(batch_window=share),
                                       security=types.SimpleNamespace(max_body_bytes=1 << 20)),
        plants=types.SimpleNamespace(plants=plants))
    front = ZenohFront(ZenohSettings(enabled=True), services=svc)
    front.batches = []
    front._drain = lambda items: front.batches.append(
        (time.perf_counter_ns(), [it[1].split("/")[1] for it in items]))
    return front


def _close(front, plant, form="uplink", t=None):
    front._hand_over(("sample", f"wncs/{plant}/{form}", b"{}", None,
                      time.perf_counter_ns() if t is None else t))


async def _run(front, feed, until: int, timeout_s: float = 30.0):
    """Start the slot task, call ``feed(front)`` in a thread (as zenoh's callbacks), and
    wait until ``until`` batches are drained."""
    front._loop = asyncio.get_running_loop()
    front._wake, front._full = asyncio.Event(), asyncio.Event()
    task = asyncio.create_task(front._slot_task())
    th = threading.Thread(target=feed, args=(front,))
    th.start()
    end = time.monotonic() + timeout_s
    try:
        while len(front.batches) < until and time.monotonic() < end:
            await asyncio.sleep(0.001)
    finally:
        task.cancel()
        th.join()
    return front.batches


def _active(front, *plants):
    """The plants have just closed a slot (drained before the test's own messages)."""
    now = time.perf_counter_ns()
    for p in plants:
        front._last_close[p] = now


@pytest.fixture
def no_cap(monkeypatch):
    monkeypatch.setattr(zenoh_front, "BATCH_MAX_WAIT_NS", 10**13)


def test_the_closings_of_every_active_plant_share_one_batch(no_cap):
    """A window of hours: the batch runs when the last active plant's uplink comes, not
    when the window ends; the messages of one plant before its closing come with it."""
    front = _front(0.5, {"a": 3.6e6, "b": 3.6e6, "c": 3.6e6})
    _active(front, "a", "b", "c")

    def feed(f):
        _close(f, "a")
        time.sleep(0.05)  # the slot task is waiting by now
        f._hand_over(("sample", "wncs/b/sensor/0", b"{}", None, time.perf_counter_ns()))
        _close(f, "b", "csi")
        time.sleep(0.05)
        _close(f, "c")

    batches = asyncio.run(_run(front, feed, until=1))
    assert [plants for _, plants in batches] == [["a", "b", "b", "c"]]
    assert front._expect is None


def test_a_lone_plant_and_a_complete_burst_never_wait(no_cap):
    front = _front(0.5, {"a": 3.6e6, "b": 3.6e6})
    _active(front, "a")
    batches = asyncio.run(_run(front, lambda f: _close(f, "a"), until=1, timeout_s=5.0))
    assert [plants for _, plants in batches] == [["a"]]

    front = _front(0.5, {"a": 3.6e6, "b": 3.6e6})
    _active(front, "a", "b")

    def burst(f):
        with f._lock:  # both in the inbox before the slot task looks
            f._armed = True
        _close(f, "a")
        _close(f, "b")
        with f._lock:
            f._armed = False
        f._loop.call_soon_threadsafe(f._wake.set)

    batches = asyncio.run(_run(front, burst, until=1, timeout_s=5.0))
    assert [plants for _, plants in batches] == [["a", "b"]]


def test_a_missing_plant_is_waited_for_the_window_then_the_batch_runs_without_it(no_cap):
    """The window is the share of the shortest budget of the active plants (0.2 × 100 ms),
    counted from the receipt of the oldest closing; the late plant opens the next batch."""
    front = _front(0.2, {"a": 100.0, "b": 1000.0})
    _active(front, "a", "b")
    t0 = []

    def feed(f):
        t0.append(time.perf_counter_ns())
        _close(f, "a", t=t0[0])
        time.sleep(0.3)
        _close(f, "b")

    batches = asyncio.run(_run(front, feed, until=2))
    assert [plants for _, plants in batches] == [["a"], ["b"]]
    assert batches[0][0] - t0[0] >= 20e6  # waited out 20 ms (it was not full)


def test_inactive_plants_per_device_messages_and_queries_are_not_waited_for(no_cap):
    """A plant whose last closing is older than two of its budgets is not waited for; a
    sensor packet or a query alone opens no wait; with window 0 nothing waits."""
    front = _front(0.5, {"a": 10.0, "b": 10.0})
    front._last_close["b"] = time.perf_counter_ns() - 21_000_000  # 21 ms: > 2 × 10 ms
    _active(front, "a")
    batches = asyncio.run(_run(front, lambda f: _close(f, "a"), until=1, timeout_s=5.0))
    assert [plants for _, plants in batches] == [["a"]] and "b" not in front._last_close

    front = _front(0.5, {"a": 3.6e6, "b": 3.6e6})
    _active(front, "a", "b")

    def packets(f):
        f._hand_over(("sample", "wncs/a/sensor/1", b"{}", None, time.perf_counter_ns()))
        time.sleep(0.05)
        f._hand_over(("query", "wncs/a/step", b"{}", None, time.perf_counter_ns()))

    batches = asyncio.run(_run(front, packets, until=2, timeout_s=5.0))
    assert [plants for _, plants in batches] == [["a"], ["a"]]

    front = _front(0.0, {"a": 3.6e6, "b": 3.6e6})
    _active(front, "a", "b")
    batches = asyncio.run(_run(front, lambda f: _close(f, "a"), until=1, timeout_s=5.0))
    assert [plants for _, plants in batches] == [["a"]]


def test_the_wait_is_capped_whatever_the_budget(monkeypatch):
    monkeypatch.setattr(zenoh_front, "BATCH_MAX_WAIT_NS", 30_000_000)
    front = _front(0.5, {"a": 3.6e6, "b": 3.6e6})  # half an hour's share: capped at 30 ms
    _active(front, "a", "b")
    batches = asyncio.run(_run(front, lambda f: _close(f, "a"), until=1, timeout_s=10.0))
    assert [plants for _, plants in batches] == [["a"]]


def test_without_a_window_no_plant_is_remembered_and_with_one_only_known_plants_stay():
    """A flood of made-up plant names' CSI leaves nothing behind: without a window the
    front keeps no receipts; with one, a drain forgets the plants it does not serve."""
    front = _front(0.0, {"a": 10.0})
    front._loop = types.SimpleNamespace(call_soon_threadsafe=lambda *a: None)
    front._wake = asyncio.Event()
    for k in range(1000):
        _close(front, f"made-up-{k}", "csi")
    assert front._last_close == {}

    front = _front(0.5, {"a": 3.6e6})

    def flood(f):
        for k in range(1000):
            _close(f, f"made-up-{k}", "csi")

    asyncio.run(_run(front, flood, until=1, timeout_s=5.0))
    assert set(front._last_close) <= {f"made-up-{k}" for k in range(1000)}
    asyncio.run(_run(front, lambda f: _close(f, "a"), until=2, timeout_s=5.0))
    assert set(front._last_close) == {"a"}


def test_a_failing_wait_does_not_stop_the_slot_task():
    """A bug in the wait is counted and the queue is drained without it, every time."""
    front = _front(0.5, {"a": 3.6e6, "b": 3.6e6})
    failed = []
    front._failed = failed.append

    async def broken():
        raise RuntimeError("a bug")

    front._gather = broken

    def feed(f):
        _close(f, "a")
        time.sleep(0.05)
        _close(f, "b")

    batches = asyncio.run(_run(front, feed, until=2, timeout_s=5.0))
    assert [plants for _, plants in batches] == [["a"], ["b"]]
    assert failed == ["the batch window's wait"] * 2
