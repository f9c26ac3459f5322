"""Bench suites (a name -> its scenarios) and the straight-line lower bound of a makespan.

Pure: scenario names and ``Scenario`` objects in, names and seconds out.

- ``paper``: the paper's §Results environments (obstacle-free with 2 to 10 turtlebots, dense and
  mixed; the intersection with 10 turtlebots and with 13 aerial robots; the unstructured field
  with 7 turtlebots and with 8 aerial robots).
- ``literature``: the benchmarks MADER, EGO-Swarm and ORCA report on (antipodal circles of 8, 16
  and 32 discs, a random swap of 10 discs, 8 discs through a walled cross).
- ``all``: both; ``smoke``: two tiny ones, to check the machinery in a minute.
"""

from __future__ import annotations

import math

import numpy as np

from protocol.scenario import Scenario

PAPER = (
    "free-2",
    "free-6",
    "free-10",
    "free-dense-10",
    "free-mixed-10",
    "intersection-10",
    "intersection-aerial-13",
    "unstructured-7",
    "unstructured-aerial-8",
)
# circle-32-r4: the literature's 4 m circle (the generator alone would widen it to 4.6 m so that
# neighbours start 0.5 m apart; at 4 m they start 0.38 m apart, still clear).
LITERATURE = ("circle-8", "circle-16", "circle-32-r4", "random-swap-10", "cross-8")
SMOKE = ("empty-swap-2", "circle-4")
SUITES: dict[str, tuple[str, ...]] = {
    "paper": PAPER,
    "literature": LITERATURE,
    "all": PAPER + LITERATURE,
    "smoke": SMOKE,
}


def expand(targets) -> list[str]:
    """Suite names replaced by their scenarios, in order, each scenario once."""
    out: list[str] = []
    for t in targets:
        for name in SUITES.get(t, (t,)):
            if name not in out:
                out.append(name)
    return out


def robot_lower_bound_s(robot) -> float:
    """The soonest ``robot`` (a ``RobotSpec``) can be at its final goal, s of sim time.

    Straight lines at v_max from the start through every waypoint in turn (a goal with
    waypoints cannot be reached sooner than the polyline through them; with none it is the
    start-to-goal distance over v_max, the issue's definition); a timed waypoint (absolute sim
    time ``t``) cannot be left before its time. Acceleration limits, turning on the spot and the
    goal tolerance are ignored, so it is a bound, not an estimate.
    """
    v = robot.model.v_max_mps
    t = 0.0
    here = np.asarray(robot.start_xy, float)
    for w in robot.waypoints:
        p = np.asarray(w.p, float)
        t += float(np.hypot(*(p - here))) / v
        if w.t is not None:
            t = max(t, float(w.t))
        here = p
    return t


def lower_bound_s(scenario: Scenario) -> float:
    """The straight-line lower bound of the makespan: the slowest robot's bound, s."""
    return max((robot_lower_bound_s(r) for r in scenario.robots), default=0.0)


def makespan_ratio(makespan_s: float | None, lower_bound: float | None) -> float | None:
    """``makespan / lower bound`` (None when either is missing or the bound is ~0)."""
    if makespan_s is None or lower_bound is None or not lower_bound > 1e-9:
        return None
    r = float(makespan_s) / float(lower_bound)
    return round(r, 4) if math.isfinite(r) else None
