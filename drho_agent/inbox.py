"""What the Zenoh callbacks hand to the agent's threads: latest-wins slots and a bounded queue.

Callbacks only decode and put; they never wait on the planner. Decoding failures are counted per
key and reason, and logged at most once a second per key, so a flood of garbage cannot crash or
stall the agent nor flood its log.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass


@dataclass
class Stamped:
    """A decoded message and the wall time (``time.perf_counter``) it was received."""

    msg: object
    wall_s: float
    seq: int


class Inbox:
    """Thread-safe hand-off between Zenoh callbacks and the preparation/feedback threads."""

    def __init__(self, state_queue: int = 512, log=sys.stderr) -> None:
        self.cond = threading.Condition()
        self._slots: dict[str, Stamped] = {}
        self._seq = 0
        self.states: deque = deque(maxlen=state_queue)
        self.states_overflow = 0
        self.dropped: Counter = Counter()
        self._last_log: dict[str, float] = {}
        self._log = log

    def put(self, slot: str, msg: object, wake: bool = True) -> None:
        """Replace ``slot`` with ``msg`` (latest wins); ``wake``: and wake any waiter (only for
        what a waiter waits for: each wake-up is a thread switch and a GIL hand-over)."""
        with self.cond:
            self._seq += 1
            self._slots[slot] = Stamped(msg, time.perf_counter(), self._seq)
            if wake:
                self.cond.notify_all()

    def get(self, slot: str) -> Stamped | None:
        with self.cond:
            return self._slots.get(slot)

    def peek_locked(self, slot: str) -> Stamped | None:
        """``slot``'s message for a predicate already running under ``cond`` (see ``wait``)."""
        return self._slots.get(slot)

    def take(self, slot: str) -> Stamped | None:
        """Remove and return ``slot``'s message (None if nothing new)."""
        with self.cond:
            return self._slots.pop(slot, None)

    def push_state(self, msg: object, crc: int = 0) -> None:
        """Queue a neighbour's state, with the CRC-32 of its payload (what a replay matches)."""
        with self.cond:
            if len(self.states) == self.states.maxlen:
                self.states_overflow += 1
            self.states.append((msg, crc))

    def take_states(self) -> tuple[list, list]:
        """The states queued since the last take, and their payloads' CRC-32s, oldest first."""
        with self.cond:
            pairs = list(self.states)
            self.states.clear()
        return [m for m, _ in pairs], [c for _, c in pairs]

    def reject(self, key: str, reason: str) -> None:
        """Count a dropped message; log it at most once a second per key."""
        now = time.monotonic()
        with self.cond:
            self.dropped[(key, reason)] += 1
            total = sum(n for (k, _), n in self.dropped.items() if k == key)
            if now - self._last_log.get(key, -1e9) < 1.0:
                return
            self._last_log[key] = now
        print(
            f"drho-agent: dropped a message on {key}: {reason} ({total} so far)",
            file=self._log,
            flush=True,
        )

    @property
    def dropped_total(self) -> int:
        with self.cond:
            return sum(self.dropped.values())

    def wait(self, predicate, timeout_s: float) -> bool:
        """Block until ``predicate()`` (evaluated under the lock) is true or the timeout passes."""
        with self.cond:
            return self.cond.wait_for(predicate, timeout_s)
