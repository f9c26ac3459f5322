"""An agent process on its own (issue 5 §1): lost clock and odometry for 1 s -> one braking
trajectory, then it waits; a world that only pauses (lockstep: the clock goes on, sim time
stands) is not lost."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from protocol import Clock, Keys, Odom, Trajectory, decode, encode, evaluate
from tests.helpers import Background, wait_for

pytestmark = pytest.mark.integration


class _FakeWorld:
    """Publishes clock (100 Hz) and robot a's odometry (50 Hz) at rest at its start, from a
    thread, until told to stop either; sim time can be frozen (a lockstep pause)."""

    def __init__(self, session, keys: Keys, start_p) -> None:
        self.clock_pub = session.declare_publisher(keys.clock())
        self.odom_pub = session.declare_publisher(keys.odom("a"))
        self.p = np.asarray(start_p, float)
        self.t = 0.0
        self.frozen = False
        self.clock_on = self.odom_on = True
        self._loop = Background(self._run)

    def _run(self, stop: threading.Event) -> None:
        i = 0
        while not stop.wait(0.01):
            if not self.frozen:
                self.t += 0.01
            if self.clock_on:
                self.clock_pub.put(encode(Clock(stamp=self.t)))
            if self.odom_on and i % 2 == 0:
                z = np.zeros(2)
                self.odom_pub.put(
                    encode(Odom(stamp=self.t, p=self.p, v=z, a=z, yaw=0.0, yaw_rate=0.0))
                )
            i += 1

    def close(self) -> None:
        self._loop.close()


def test_agent_brakes_when_the_world_is_lost_but_not_when_it_pauses(
    procs, ns, port, zsession_factory
):
    keys = Keys(ns)
    s = zsession_factory(listen_port=port)
    trajs: list[tuple[float, Trajectory]] = []
    s.declare_subscriber(
        keys.traj("a"),
        lambda smp: trajs.append((time.monotonic(), decode(Trajectory, smp.payload.to_bytes()))),
    )
    agent = procs.start(
        "run",
        "--robot",
        "a",
        "--scenario",
        "empty-swap-2",
        "--namespace",
        ns,
        "--connect",
        f"tcp/127.0.0.1:{port}",
        module="drho_agent",
        name="agent",
    )
    from protocol.scenario import load_scenario

    start = load_scenario("empty-swap-2").robot("a").start_xy
    world = _FakeWorld(s, keys, start)
    try:
        wait_for(lambda: len(trajs) > 10, 60, what="the agent to plan")
        # A lockstep pause: no odometry, the clock goes on at a standing sim time. Not lost.
        world.odom_on, world.frozen = False, True
        time.sleep(0.3)
        n_paused = len(trajs)
        time.sleep(2.0)
        assert len(trajs) == n_paused, "the agent published during a pause (it braked)"
        # Resumed, then everything stops: one braking trajectory after ~1 s, then nothing.
        world.odom_on, world.frozen = True, False
        wait_for(lambda: len(trajs) > n_paused + 5, 20, what="planning to resume")
        world.odom_on = world.clock_on = False
        t_lost = time.monotonic()
        time.sleep(0.2)
        n_before = len(trajs)
        wait_for(lambda: len(trajs) > n_before, 5, what="a braking trajectory")
        t_brake, brake = trajs[-1]
        assert 0.8 < t_brake - t_lost < 2.5
        assert np.allclose(evaluate(brake, brake.t0), start, atol=1e-6)  # from where it is
        time.sleep(1.0)
        assert len(trajs) == n_before + 1  # braked once, then waits
    finally:
        world.close()
        rc = procs.stop(agent)
    out, err = procs.output(agent)
    assert rc == 0, err[-2000:]
    assert err.count("braking and waiting") == 1, err[-2000:]
