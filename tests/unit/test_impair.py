"""Receiver-side impairment: spec parsing, key matching, seeded schedules and the delay line."""

from __future__ import annotations

import json
import math
import threading
import time

import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocol.errors import ProtocolError
from protocol.impair import (
    REORDER_WINDOW_MIN_S,
    DelayLine,
    ImpairError,
    Impairment,
    ImpairSpec,
    matches,
    parse_config,
    parse_spec,
    parse_specs,
    receiver_seed,
    to_text,
)

N = 20_000


def _within_5_sigma(k: int, n: int, p: float) -> bool:
    return abs(k - n * p) <= 5 * math.sqrt(n * p * (1 - p)) + 1


def _wait_for(pred, timeout_s: float = 10.0) -> bool:
    """Poll ``pred`` until true; the timeout is only a safety net, never what a test measures."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.002)
    return pred()


class FakeClock:
    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


# --- parsing -----------------------------------------------------------------------------------


def test_parse_spec_reads_every_option_and_defaults_the_rest_to_zero():
    s = parse_spec("fleet/state:delay=0.3,loss=0.2")
    assert s == ImpairSpec("fleet/state", delay_s=0.3, loss=0.2)
    assert (s.jitter_s, s.dup, s.reorder) == (0.0, 0.0, 0.0)
    s = parse_spec(" robot/*/odom : jitter = 0.02 , dup=1, reorder=0 ")
    assert s == ImpairSpec("robot/*/odom", jitter_s=0.02, dup=1.0)
    full = parse_spec("world/**:delay=1,jitter=2e-3,loss=0,dup=0.5,reorder=1")
    assert full == ImpairSpec("world/**", 1.0, 0.002, 0.0, 0.5, 1.0)
    assert parse_spec("clock") == parse_spec("clock:") == ImpairSpec("clock")
    assert parse_specs(["clock", "fleet/state:loss=1"]) == [
        ImpairSpec("clock"),
        ImpairSpec("fleet/state", loss=1.0),
    ]


@pytest.mark.parametrize(
    "text, field, fragment",
    [
        ("fleet/state:loss=2", "loss", "[0, 1]"),
        ("fleet/state:loss=-0.1", "loss", "[0, 1]"),
        ("fleet/state:dup=1.5", "dup", "[0, 1]"),
        ("fleet/state:reorder=abc", "reorder", "'abc'"),
        ("fleet/state:delay=-1", "delay", ">= 0"),
        ("fleet/state:jitter=-0.01", "jitter", ">= 0"),
        ("fleet/state:delay=nan", "delay", "'nan'"),
        ("fleet/state:delay=inf", "delay", "finite"),
        ("fleet/state:delay=", "delay", "got ''"),
        ("fleet/state:loss", "loss", "got ''"),
        ("fleet/state:speed=1", "speed", "delay, jitter, loss, dup, reorder"),
        ("fleet/state:loss=0.1,loss=0.2", "loss", "at most once"),
        ("fleet/state:loss=0.1,", "option", "empty option"),
        (":loss=0.1", "key", "got ''"),
        ("", "key", "got ''"),
        ("fleet//state:loss=0.1", "key", "chunk ''"),
        ("/fleet/state", "key", "chunk ''"),
        ("robot/a*/odom", "key", "chunk 'a*'"),
        ("robot/$*/odom", "key", "chunk '$*'"),
        ("drho/ns/fleet/state:loss=0.1", "key", "drho/<ns>/"),
    ],
)
def test_bad_specs_raise_an_error_naming_the_spec_and_the_field(text, field, fragment):
    with pytest.raises(ImpairError) as info:
        parse_spec(text)
    e = info.value
    assert isinstance(e, ProtocolError) and e.field == field
    assert repr(text) in str(e) and f": {field}: " in str(e) and fragment in str(e)


def test_spec_values_are_checked_on_construction_too():
    with pytest.raises(ImpairError, match="loss") as info:
        ImpairSpec("fleet/state", loss=1.01)
    assert info.value.field == "loss"
    with pytest.raises(ImpairError) as info:
        ImpairSpec("fleet/state", delay_s=True)
    assert info.value.field == "delay"


def test_to_text_is_canonical():
    assert (
        to_text(parse_spec("fleet/state: loss=0.2 ,delay=0.30")) == "fleet/state:delay=0.3,loss=0.2"
    )
    assert to_text(parse_spec("robot/*/odom:jitter=0.02,dup=0")) == "robot/*/odom:jitter=0.02"
    assert to_text(parse_spec("world/**:delay=2,reorder=1")) == "world/**:delay=2,reorder=1"
    assert to_text(ImpairSpec("clock")) == "clock"


_prob = st.floats(min_value=0.0, max_value=1.0)
_time = st.floats(min_value=0.0, max_value=1e6)


@given(
    key=st.sampled_from(["fleet/state", "robot/*/odom", "**", "world/**/map", "a-b/c_d.e"]),
    delay=_time,
    jitter=_time,
    loss=_prob,
    dup=_prob,
    reorder=_prob,
)
def test_text_round_trips_exactly(key, delay, jitter, loss, dup, reorder):
    spec = ImpairSpec(key, delay, jitter, loss, dup, reorder)
    assert parse_spec(to_text(spec)) == spec


def test_parse_config_takes_a_toml_table_or_a_list():
    data = {
        "title": "ignored",
        "impair": [
            {"key": "fleet/state", "delay": 0.3, "loss": 0.2},
            "robot/*/odom:jitter=0.02",
            {"key": "clock"},
        ],
    }
    want = [
        ImpairSpec("fleet/state", delay_s=0.3, loss=0.2),
        ImpairSpec("robot/*/odom", jitter_s=0.02),
        ImpairSpec("clock"),
    ]
    assert parse_config(data) == want
    assert parse_config(data["impair"]) == want
    assert parse_config(["fleet/state:dup=1"]) == [ImpairSpec("fleet/state", dup=1.0)]
    assert parse_config({"other": 1}) == []


@pytest.mark.parametrize(
    "item, field, fragment",
    [
        ({"key": "fleet/state", "loss": 1.5}, "loss", "impair[1] (key 'fleet/state')"),
        ({"key": "fleet/state", "delay": "0.3"}, "delay", "got '0.3'"),
        ({"key": "fleet/state", "dup": True}, "dup", "got True"),
        ({"key": "fleet/state", "delay_s": 0.3}, "delay_s", "key or one of"),
        ({"delay": 0.3}, "key", "impair[1]: key"),
        ({"key": ""}, "key", "got ''"),
        (3, "impair", "impair[1]"),
        ("fleet/state:loss=7", "loss", "'fleet/state:loss=7'"),
    ],
)
def test_parse_config_errors_name_the_item_and_field(item, field, fragment):
    with pytest.raises(ImpairError) as info:
        parse_config({"impair": [{"key": "clock"}, item]})
    assert info.value.field == field and fragment in str(info.value)


def test_parse_config_wants_a_list():
    with pytest.raises(ImpairError, match="a list"):
        parse_config({"impair": {"key": "clock"}})


# --- matching ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "pattern, key, want",
    [
        ("fleet/state", "fleet/state", True),
        ("fleet/state", "fleet/states", False),
        ("fleet/state", "fleet", False),
        ("fleet", "fleet/state", False),
        ("robot/*/odom", "robot/a/odom", True),
        ("robot/*/odom", "robot/a/scan", False),
        ("robot/*/odom", "robot/odom", False),
        ("robot/*/odom", "robot/a/b/odom", False),
        ("robot/*", "robot/a", True),
        ("robot/*", "robot/a/odom", False),
        ("*", "clock", True),
        ("*", "fleet/state", False),
        ("**", "clock", True),
        ("**", "robot/a/odom", True),
        ("robot/**", "robot/a/odom", True),
        ("robot/**", "robot", True),
        ("robot/**", "world/map", False),
        ("robot/**/odom", "robot/odom", True),
        ("robot/**/odom", "robot/a/odom", True),
        ("robot/**/odom", "robot/a/b/odom", True),
        ("robot/**/odom", "robot/a/odom/x", False),
        ("**/odom", "robot/a/odom", True),
        ("**/odom", "robot/a/scan", False),
        ("**/**/state", "fleet/state", True),
        ("*/*/odom", "robot/a/odom", True),
        ("robot/*/*", "robot/a/goal_ack", True),
    ],
)
def test_matches_follows_zenoh_wildcards(pattern, key, want):
    assert matches(pattern, key) is want


# --- schedules ---------------------------------------------------------------------------------


def test_unmatched_keys_are_delivered_now_and_first_match_wins():
    imp = Impairment(
        [parse_spec("robot/a/odom"), parse_spec("robot/*/odom:loss=1"), parse_spec("**:delay=5")]
    )
    assert imp.schedule("robot/a/odom", 10.0) == [10.0]  # the pass-through spec wins
    assert imp.schedule("robot/b/odom", 10.0) == []  # loss=1
    assert imp.schedule("world/map", 10.0) == [15.0]
    assert Impairment([parse_spec("fleet/state:loss=1")]).schedule("clock", 3.5) == [3.5]
    assert Impairment([]).schedule("clock", 3.5) == [3.5]
    assert imp.spec_for("robot/b/odom") == ImpairSpec("robot/*/odom", loss=1.0)
    assert imp.spec_for("robot/b/odom/x") == ImpairSpec("**", delay_s=5.0)
    stats = imp.stats()
    assert stats["robot/a/odom"]["received"] == 1 and stats["robot/a/odom"]["delivered"] == 1
    assert stats["robot/*/odom:loss=1"]["dropped"] == 1
    assert stats["**:delay=5"]["delayed"] == 1


def test_a_key_given_twice_is_an_error():
    with pytest.raises(ImpairError, match=r"impair\[0\]") as info:
        Impairment(parse_specs(["fleet/state:loss=0.1", "clock", "fleet/state:delay=1"]))
    assert info.value.field == "key"


def _run(imp: Impairment, key: str, n: int = N, dt_s: float = 0.01) -> list[list[float]]:
    return [imp.schedule(key, i * dt_s) for i in range(n)]


def test_observed_rates_match_the_configured_ones():
    spec = parse_spec("fleet/state:delay=0.3,jitter=0.05,loss=0.2,dup=0.1,reorder=0.15")
    imp = Impairment([spec], seed=7)
    out = _run(imp, "fleet/state")
    st_ = imp.stats()[to_text(spec)]
    copies = sum(len(o) for o in out)
    lost = sum(1 for o in out if not o)
    doubled = sum(1 for o in out if len(o) == 2)
    assert all(len(o) <= 2 for o in out)
    assert st_["received"] == N and st_["dropped"] == lost and st_["duplicated"] == doubled
    assert st_["delivered"] == copies == N - lost + doubled
    assert _within_5_sigma(lost, N, 0.2)
    assert _within_5_sigma(doubled, N - lost, 0.1)
    assert _within_5_sigma(st_["reordered"], copies, 0.15)
    assert st_["delayed"] == copies  # delay > 0: every copy is held
    json.dumps(imp.stats())


def test_rates_at_the_extremes_are_exact():
    imp = Impairment(parse_specs(["a:loss=1", "b:dup=1", "c:loss=0,dup=0,reorder=0"]), seed=1)
    assert all(imp.schedule("a", i) == [] for i in range(1000))
    assert all(len(imp.schedule("b", i)) == 2 for i in range(1000))
    assert all(imp.schedule("c", float(i)) == [float(i)] for i in range(1000))
    stats = imp.stats()
    assert stats["c"]["delayed"] == 0 and stats["c"]["reordered"] == 0


def test_delays_are_uniform_within_delay_and_delay_plus_jitter():
    delay, jitter = 0.3, 0.05
    imp = Impairment([ImpairSpec("robot/*/odom", delay_s=delay, jitter_s=jitter)], seed=3)
    # Arrivals 1 s apart: the key's in-order clamp never binds, so these are the drawn delays.
    delays = [t - i for i, o in enumerate(_run(imp, "robot/a/odom", dt_s=1.0)) for t in o]
    assert len(delays) == N
    assert all(delay <= d <= delay + jitter for d in delays)
    assert min(delays) < delay + 0.01 * jitter and max(delays) > delay + 0.99 * jitter
    mean_sd = jitter / math.sqrt(12) / math.sqrt(N)
    assert abs(sum(delays) / N - (delay + jitter / 2)) < 5 * mean_sd


def test_jitter_keeps_a_keys_order_and_the_delay_bounds():
    delay, jitter = 0.1, 0.05
    imp = Impairment([ImpairSpec("fleet/state", delay_s=delay, jitter_s=jitter, dup=0.3)], seed=4)
    out = _run(imp, "fleet/state", dt_s=0.001)  # arrivals much closer than the jitter
    releases = [t for o in out for t in o]
    assert releases == sorted(releases)
    assert all(
        delay <= t - i * 0.001 <= delay + jitter + 1e-12 for i, o in enumerate(out) for t in o
    )


def test_reorder_makes_later_messages_overtake_held_ones():
    delay, jitter = 0.05, 0.01
    window = max(delay + jitter, REORDER_WINDOW_MIN_S)
    imp = Impairment([ImpairSpec("fleet/state", delay_s=delay, jitter_s=jitter, reorder=0.2)], 5)
    out = _run(imp, "fleet/state", dt_s=0.005)
    firsts = [o[0] for o in out]
    overtaken = sum(1 for a, b in zip(firsts, firsts[1:], strict=False) if b < a)
    assert overtaken > 0.05 * N
    assert all(
        delay <= t - i * 0.005 <= delay + jitter + window + 1e-12
        for i, o in enumerate(out)
        for t in o
    )
    # Reorder alone (no delay) still reorders: the window has a floor.
    imp = Impairment([ImpairSpec("fleet/state", reorder=0.2)], seed=5)
    firsts = [o[0] for o in _run(imp, "fleet/state", n=2000, dt_s=0.005)]
    assert firsts != sorted(firsts)


def test_same_seed_same_schedules_different_seed_different():
    specs = parse_specs(["robot/*/odom:delay=0.1,jitter=0.1,loss=0.3,dup=0.2,reorder=0.2"])
    a = _run(Impairment(specs, seed=11), "robot/a/odom", n=2000)
    b = _run(Impairment(specs, seed=11), "robot/a/odom", n=2000)
    c = _run(Impairment(specs, seed=12), "robot/a/odom", n=2000)
    assert a == b and a != c
    assert [len(x) for x in a] != [len(x) for x in c]  # the decisions differ, not only delays


def test_one_keys_traffic_does_not_shift_another_keys_decisions():
    text = "robot/*/odom:delay=0.1,jitter=0.1,loss=0.3,dup=0.2,reorder=0.2"
    alone = _run(Impairment(parse_specs([text]), seed=2), "robot/a/odom", n=3000)
    # Same key under another receiver's traffic: other robots on the same spec, another spec
    # (listed first, so spec order does not matter either), and unmatched keys.
    imp = Impairment(parse_specs(["fleet/state:loss=0.5,dup=0.5", text]), seed=2)
    mixed = []
    for i in range(3000):
        for k in range(i % 4):
            imp.schedule(f"robot/r{k}/odom", i * 0.01)
        imp.schedule("fleet/state", i * 0.01)
        imp.schedule("clock", i * 0.01)
        mixed.append(imp.schedule("robot/a/odom", i * 0.01))
    assert mixed == alone
    # Two robots matching one spec still draw differently.
    assert _run(Impairment(parse_specs([text]), seed=2), "robot/b/odom", n=3000) != alone


def test_a_higher_loss_drops_a_superset_with_the_same_seed():
    low = _run(Impairment([ImpairSpec("clock", loss=0.2)], seed=9), "clock", n=5000)
    high = _run(Impairment([ImpairSpec("clock", loss=0.3)], seed=9), "clock", n=5000)
    lost_low = {i for i, o in enumerate(low) if not o}
    lost_high = {i for i, o in enumerate(high) if not o}
    assert lost_low < lost_high
    # Options off or on, a message draws the same numbers: the delays of what both deliver agree.
    spec = dict(delay_s=0.1, jitter_s=0.2)
    none = _run(Impairment([ImpairSpec("clock", **spec)], seed=9), "clock", n=5000, dt_s=1.0)
    some = _run(Impairment([ImpairSpec("clock", loss=0.5, **spec)], seed=9), "clock", 5000, 1.0)
    assert all(b == a for a, b in zip(none, some, strict=True) if b)


def test_receiver_seeds_are_stable_and_distinct():
    assert receiver_seed(1, "a") == receiver_seed(1, "a")
    assert len({receiver_seed(1, "a"), receiver_seed(1, "b"), receiver_seed(2, "a")}) == 3
    spec = [ImpairSpec("fleet/state", loss=0.5)]
    a = _run(Impairment(spec, receiver_seed(1, "a")), "fleet/state", n=500)
    b = _run(Impairment(spec, receiver_seed(1, "b")), "fleet/state", n=500)
    assert a != b


# --- delay line --------------------------------------------------------------------------------


def test_due_payloads_are_delivered_at_once_in_the_callers_thread():
    got = []
    line = DelayLine(lambda p: got.append((p, threading.current_thread())), clock=FakeClock(5.0))
    assert line.put(5.0, "now") and line.put(1.0, "late")
    assert got == [("now", threading.current_thread()), ("late", threading.current_thread())]
    assert line.stats()["immediate"] == 2 and line.stats()["pending"] == 0
    assert line.close()


def test_delivers_in_release_order_from_the_worker():
    clock = FakeClock(0.0)
    got = []
    line = DelayLine(lambda p: got.append((p, threading.current_thread().name)), clock, name="o")
    for t, p in [(3.0, "c"), (1.0, "a"), (2.0, "b"), (1.0, "a2"), (2.5, "b2")]:
        assert line.put(t, p)
    assert line.pending == 5 and got == []  # nothing is due on the fake clock
    clock.t = 2.0
    assert _wait_for(lambda: len(got) == 3)
    assert [p for p, _ in got] == ["a", "a2", "b"] and line.pending == 2
    clock.t = 10.0
    assert _wait_for(lambda: len(got) == 5)
    assert [p for p, _ in got] == ["a", "a2", "b", "b2", "c"]
    assert {name for _, name in got} == {"drho-delayline-o"}
    assert line.stats() == {
        "delivered": 5,
        "immediate": 0,
        "overflow": 0,
        "dropped_closed": 0,
        "errors": 0,
        "pending": 0,
    }
    assert line.close()


def test_a_due_payload_waits_behind_pending_ones():
    clock = FakeClock(0.0)
    got = []
    line = DelayLine(got.append, clock)
    line.put(5.0, "x")
    line.put(0.0, "y")  # due, but the line is not empty: the worker delivers it
    assert _wait_for(lambda: got == ["y"])
    assert line.pending == 1 and line.stats()["immediate"] == 0
    clock.t = 5.0
    assert _wait_for(lambda: got == ["y", "x"])
    line.close()


def test_real_clock_short_delays_come_out_in_order():
    got = []
    line = DelayLine(got.append)
    now = line.clock()
    for i in reversed(range(20)):
        line.put(now + 0.3 + 0.001 * i, i)  # a margin: the first put must not be due
    assert _wait_for(lambda: len(got) == 20)
    assert got == list(range(20))
    line.close()


def test_impairment_through_the_line_delivers_what_it_scheduled():
    clock = FakeClock(0.0)
    got = []
    line = DelayLine(got.append, clock)
    imp = Impairment([ImpairSpec("fleet/state", delay_s=1.0, jitter_s=1.0, dup=0.3, loss=0.1)])
    want = []
    for i in range(200):  # arrivals over 0.2 s, all held >= 1 s while the line's clock stands still
        for t in imp.schedule("fleet/state", i * 0.001):
            want.append((t, i))
            line.put(t, i)
    assert got == []
    clock.t = 100.0
    assert _wait_for(lambda: len(got) == len(want))
    assert got == [i for _, i in sorted(want)] and line.pending == 0
    line.close()


def test_close_stops_the_worker_and_counts_what_was_pending():
    clock = FakeClock(0.0)
    got = []
    line = DelayLine(got.append, clock, name="closing")

    def worker_alive() -> bool:
        return any(t.name == "drho-delayline-closing" for t in threading.enumerate())

    line.put(1.0, "a")
    line.put(2.0, "b")
    assert worker_alive()
    assert line.close() is True
    assert not worker_alive()
    assert line.put(0.0, "after") is False
    clock.t = 10.0
    time.sleep(0.05)
    assert got == []
    stats = line.stats()
    assert stats["dropped_closed"] == 3 and stats["pending"] == 0 and stats["delivered"] == 0
    assert line.close() is True  # twice is fine


def test_close_of_an_idle_line_and_from_inside_deliver():
    assert DelayLine(print).close() is True  # never started a worker
    clock = FakeClock(0.0)
    line = DelayLine(lambda p: line.close(), clock, name="self-close")
    line.put(1.0, "a")
    line.put(1.0, "b")
    clock.t = 1.0
    assert _wait_for(
        lambda: not any(t.name == "drho-delayline-self-close" for t in threading.enumerate())
    )
    assert line.stats()["delivered"] == 1 and line.stats()["dropped_closed"] == 1


def test_overflow_drops_the_new_item_and_counts_it():
    clock = FakeClock(0.0)
    got = []
    line = DelayLine(got.append, clock, max_pending=3)
    results = [line.put(1.0 + i, i) for i in range(5)]
    assert results == [True, True, True, False, False]
    assert line.pending == 3 and line.overflow == 2
    clock.t = 10.0
    assert _wait_for(lambda: got == [0, 1, 2])
    assert line.put(20.0, 9) and line.pending == 1  # room again
    line.close()
    with pytest.raises(ValueError, match="max_pending"):
        DelayLine(got.append, max_pending=0)


def test_deliver_errors_are_counted_and_do_not_stop_the_line():
    clock = FakeClock(0.0)
    got, seen = [], []

    def deliver(p):
        if p == "bad":
            raise RuntimeError("boom")
        got.append(p)

    line = DelayLine(deliver, clock, on_error=seen.append)
    for t, p in [(1.0, "bad"), (2.0, "good"), (3.0, "bad"), (4.0, "fine")]:
        line.put(t, p)
    clock.t = 10.0
    assert _wait_for(lambda: got == ["good", "fine"])
    line.put(10.0, "bad")  # the immediate path counts too, and does not raise
    assert line.errors == 3 and "boom" in line.last_error
    assert len(seen) == 3 and all(isinstance(e, RuntimeError) for e in seen)

    def failing_hook(e):
        raise ValueError("hook")

    line2 = DelayLine(deliver, clock, on_error=failing_hook)
    line2.put(0.0, "bad")
    line2.put(20.0, "bad")
    line2.put(20.0, "ok")
    clock.t = 30.0
    assert _wait_for(lambda: got[-1:] == ["ok"])
    assert line2.errors == 2
    line.close()
    line2.close()
