"""Bench suites (a name -> its scenarios) and the straight-line lower bound of a makespan.

Pure: scenario names and ``Scenario`` objects in, names and seconds out.

- ``paper``: the paper's §Results environments (obstacle-free with 2 to 10 turtlebots, dense and
  mixed; the intersection with 10 turtlebots and with 13 aerial robots; the unstructured field
  with 7 turtlebots and with 8 aerial robots).
- ``literature``: the benchmarks MADER, EGO-Swarm and ORCA report on (antipodal circles of 8, 16
  and 32 discs, a random swap of 10 discs, 8 discs through a walled cross).
- ``all``: both; ``smoke``: two tiny ones, to check the machinery in a minute.
- ``robustness``: rows, not only scenarios (``Variant``: a scenario launched a particular way):
  circle-16, default, random-swap-10 and cross-8 under delay and loss on ``fleet/state`` and one
  jitter-and-reorder mix; an agent of ``default`` killed, one frozen; every goal of ``default``
  replaced twice at 2 s (the goal storm); ``default`` and circle-16 in real time
  (``--no-lockstep``) on 2 cores and on 1.
- ``stress``: ``random-mixed-<seed>`` for a range of seeds (``stress_names``; run by
  ``drho_world.bench.stress``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drho_world.launcher import Fault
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


@dataclass(frozen=True)
class Variant:
    """A bench row: ``scenario`` launched a particular way, named ``label`` in the table.

    ``impair``: ``--impair`` specs handed to every agent; ``lockstep``, ``rtf``: as for
    ``drho-world launch`` (``rtf`` 0: as fast as lockstep allows, the bench's default);
    ``cpus``: pin every process of the fleet to these CPUs; ``fault``: a ``Fault`` (or its tuple
    ``(kind, robot, at_sim_s, freeze_s)``) the launcher injects. A killed agent's death is
    expected: see ``expected_deaths``.
    """

    scenario: str
    label: str
    impair: tuple[str, ...] = ()
    lockstep: bool = True
    rtf: float = 0.0
    cpus: tuple[int, ...] | None = None
    fault: Fault | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "impair", tuple(self.impair))
        if self.cpus is not None:
            object.__setattr__(self, "cpus", tuple(int(c) for c in self.cpus))
        if self.fault is not None:
            object.__setattr__(self, "fault", Fault.of(self.fault))

    @property
    def expected_deaths(self) -> tuple[str, ...]:
        """The agents that die by design (a killed one), not a crash."""
        return (self.fault.robot,) if self.fault and self.fault.kind == "kill" else ()


ROBUSTNESS_SCENARIOS = ("circle-16", "default", "random-swap-10", "cross-8")
ROBUSTNESS_IMPAIR = (
    "fleet/state:delay=0",  # the baseline, in the same conditions as the impaired rows
    "fleet/state:delay=0.1",
    "fleet/state:delay=0.3",
    "fleet/state:delay=0.5",
    "fleet/state:loss=0.2",
    "fleet/state:loss=0.5",
    "fleet/state:delay=0.1,jitter=0.1,reorder=0.2",
)


def impaired(scenario: str, spec: str) -> Variant:
    """``scenario`` with ``spec`` at every agent, labelled ``circle-16 fleet/state delay=0.3``.

    In lockstep capped at rtf 1 (the launch default), not as fast as possible: impairment
    delays are wall-clock, so at rtf 1 a delay is about as long in sim time (design.md, "Fault
    injection"); at rtf 0 a 0.3 s delay would span many more sim periods on a fast machine.
    That holds while the machine keeps up: a fleet that runs below real time in lockstep (the
    table's ``rtf`` column; circle-16 on 2 cores runs at ~0.35) sees the delay shrink in sim
    time by that factor.
    """
    key, _, opts = spec.partition(":")
    return Variant(scenario, f"{scenario} {key} {opts}".rstrip(), impair=(spec,), rtf=1.0)


def faulted(scenario: str, fault) -> Variant:
    """``scenario`` with ``fault`` injected, labelled ``default kill disc1@5s``; lockstep at rtf
    1 like the impaired rows, so a freeze's wall seconds are about as many sim seconds."""
    f = Fault.of(fault)
    return Variant(scenario, f"{scenario} {f.describe()}", rtf=1.0, fault=f)


def real_time(scenario: str, cpus: tuple[int, ...]) -> Variant:
    """``scenario`` free-running at real time (``--no-lockstep``, rtf 1) with every process
    pinned to ``cpus``: late plans now cost, as on a robot."""
    n = len(cpus)
    label = f"{scenario} real-time {n} core{'s' if n != 1 else ''}"
    return Variant(scenario, label, lockstep=False, rtf=1.0, cpus=cpus)


ROBUSTNESS: tuple[Variant, ...] = (
    *(impaired(sc, spec) for sc in ROBUSTNESS_SCENARIOS for spec in ROBUSTNESS_IMPAIR),
    faulted("default", ("kill", "disc1", 5.0)),
    faulted("default", ("freeze", "disc1", 5.0, 3.0)),
    faulted("default", ("goals", "*", 2.0)),
    *(real_time(sc, cpus) for cpus in ((0, 1), (0,)) for sc in ("default", "circle-16")),
)
# The stress bench (``drho-world bench stress``): random-mixed-<seed> over a range of seeds,
# ``random-mixed-<seed>-n<robots>`` when the robot count is forced. Not part of ``all``.
STRESS = "stress"
STRESS_FAMILY = "random-mixed"


def stress_names(seeds: int, first_seed: int = 0, robots: int | None = None) -> list[str]:
    """The stress suite's scenarios: one per seed ``first_seed .. first_seed + seeds - 1``."""
    tail = "" if robots is None else f"-n{int(robots)}"
    return [f"{STRESS_FAMILY}-{s}{tail}" for s in range(first_seed, first_seed + seeds)]


# Suites of rows (variants) rather than plain scenario names; not part of ``all``.
VARIANT_SUITES: dict[str, tuple[Variant, ...]] = {"robustness": ROBUSTNESS}


def suite_names() -> list[str]:
    return [*SUITES, *VARIANT_SUITES]


def expand(targets) -> list[str | Variant]:
    """Suite names replaced by their scenarios (or rows), in order, each once."""
    out: list[str | Variant] = []
    for t in targets:
        for item in VARIANT_SUITES.get(t) or SUITES.get(t, (t,)):
            if item not in out:
                out.append(item)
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
