"""An agent process at start-up: its first scan comes before its neighbours' first states. A
neighbour the scan sees but the tracker does not know yet would be mapped as an obstacle, and
the map keeps it for good; scans wait until the feedback thread has run a few cycles."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from protocol import Clock, Diag, Keys, Odom, Scan, State, decode, encode
from tests.helpers import Background, wait_for

pytestmark = pytest.mark.integration

N_RAYS = 360
NEIGHBOUR_R_M = 0.2


def _scan_of_disc(t_s: float, origin, centre, radius_m: float) -> Scan:
    """A scan from ``origin`` (heading 0) whose only return is a disc at ``centre``."""
    inc = 2.0 * math.pi / N_RAYS
    ang = -math.pi + inc * np.arange(N_RAYS)
    d = np.c_[np.cos(ang), np.sin(ang)]
    oc = np.asarray(centre, float) - np.asarray(origin, float)
    along = d @ oc
    disc = along**2 - (oc @ oc - radius_m**2)
    hit = (disc >= 0.0) & (along > 0.0)
    ranges = np.full(N_RAYS, np.inf)
    ranges[hit] = along[hit] - np.sqrt(disc[hit])
    return Scan(
        stamp=t_s,
        dt=0.1 / N_RAYS,
        angle_min=-math.pi,
        angle_inc=inc,
        range_min=0.05,
        range_max=5.0,
        ranges=ranges.astype(np.float32),
    )


class _FakeWorld:
    """Robot a at rest with a neighbour standing 1 m ahead. Until ``heard`` is set (the agent's
    first diag: it is subscribed and has planned once), only the clock and odometry at t = 0;
    then the scan of t = 0, seeing the neighbour, and from there sim time runs at wall speed:
    clock and odometry 50 Hz, scans 10 Hz, and the neighbour's anonymous state at 25 Hz from
    0.04 s on, as a neighbour process that starts a moment later would send it."""

    def __init__(self, session, keys: Keys, start_p, neighbour_p) -> None:
        self.pubs = {
            k: session.declare_publisher(key)
            for k, key in (
                ("clock", keys.clock()),
                ("odom", keys.odom("a")),
                ("scan", keys.scan("a")),
                ("state", keys.fleet_state()),
            )
        }
        self.p, self.nb = np.asarray(start_p, float), np.asarray(neighbour_p, float)
        self.heard = threading.Event()
        self._loop = Background(self._run)

    def _tick(self, t: float, scan: bool, state: bool) -> None:
        z = np.zeros(2)
        self.pubs["clock"].put(encode(Clock(stamp=t)))
        if scan:
            self.pubs["scan"].put(encode(_scan_of_disc(t, self.p, self.nb, NEIGHBOUR_R_M)))
        self.pubs["odom"].put(encode(Odom(stamp=t, p=self.p, v=z, a=z, yaw=0.0, yaw_rate=0.0)))
        if state:
            self.pubs["state"].put(
                encode(State(stamp=t, p=self.nb, v=z, a=z, size=np.array([NEIGHBOUR_R_M])))
            )

    def _run(self, stop: threading.Event) -> None:
        while not self.heard.is_set() and not stop.wait(0.01):
            self._tick(0.0, scan=False, state=False)
        self._tick(0.0, scan=True, state=False)
        i = 1
        while not stop.wait(0.02):  # a tick of 20 ms sim per ~20 ms wall
            self._tick(round(i * 0.02, 6), scan=i % 5 == 0, state=i % 2 == 0)
            i += 1

    def close(self) -> None:
        self._loop.close()


def test_a_neighbour_seen_before_its_first_state_is_not_mapped(procs, ns, port, zsession_factory):
    from protocol.scenario import load_scenario

    keys = Keys(ns)
    s = zsession_factory(listen_port=port)
    diags: list[Diag] = []
    s.declare_subscriber(
        keys.diag("a"), lambda smp: diags.append(decode(Diag, smp.payload.to_bytes()))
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
    start = load_scenario("empty-swap-2").robot("a").start_xy
    world = _FakeWorld(s, keys, start, np.asarray(start, float) + [1.0, 0.0])
    try:
        wait_for(lambda: diags, 60, what="the agent's first plan")
        world.heard.set()
        wait_for(lambda: diags and diags[-1].stamp >= 1.5, 60, what="1.5 s of plan cycles")
        assert diags[-1].tracks == 1  # the neighbour is tracked
        assert max(d.obstacles for d in diags) == 0, [(d.stamp, d.obstacles) for d in diags[:8]]
    finally:
        world.close()
        rc = procs.stop(agent)
    assert rc == 0, procs.output(agent)[1][-2000:]
