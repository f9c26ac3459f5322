"""The callbacks-to-threads hand-off (pure threading, no Zenoh)."""

from __future__ import annotations

import io
import threading
import time

from drho_agent.inbox import Inbox


def _waiter(inbox: Inbox, slot: str, out: list) -> threading.Thread:
    """A thread counting how often its predicate is evaluated until ``slot`` holds a message."""

    def pred() -> bool:
        out.append(time.perf_counter())
        return inbox.peek_locked(slot) is not None

    t = threading.Thread(target=lambda: out.append(inbox.wait(pred, 2.0)), daemon=True)
    t.start()
    return t


def test_only_waking_puts_wake_the_waiter():
    inbox = Inbox(log=io.StringIO())
    calls: list = []
    t = _waiter(inbox, "odom", calls)
    time.sleep(0.05)
    before = len(calls)
    for i in range(50):
        inbox.put("clock", i, wake=False)
    time.sleep(0.05)
    assert len(calls) == before  # 50 clock messages, no predicate evaluation
    inbox.put("odom", "o")
    t.join(1.0)
    assert calls[-1] is True and inbox.get("odom").msg == "o"
    assert inbox.get("clock").msg == 49  # latest wins
    assert inbox.get("odom").seq > inbox.get("clock").seq


def test_take_empties_the_slot_and_states_are_bounded():
    inbox = Inbox(state_queue=3, log=io.StringIO())
    inbox.put("scan", 1, wake=False)
    assert inbox.take("scan").msg == 1 and inbox.take("scan") is None
    for i in range(5):
        inbox.push_state(i)
    assert inbox.take_states() == ([2, 3, 4], [0, 0, 0]) and inbox.states_overflow == 2
    assert inbox.take_states() == ([], [])


def test_rejects_are_counted_and_logged_at_most_once_a_second_per_key():
    log = io.StringIO()
    inbox = Inbox(log=log)
    for _ in range(100):
        inbox.reject("fleet/state", "bad msgpack")
    inbox.reject("robot/a/odom", "missing field p")
    assert inbox.dropped_total == 101
    assert inbox.dropped[("fleet/state", "bad msgpack")] == 100
    lines = log.getvalue().splitlines()
    assert len(lines) == 2 and "fleet/state" in lines[0] and "robot/a/odom" in lines[1]
