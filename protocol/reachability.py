"""Whether each robot's goal stays reachable once the others stand at theirs.

A robot that arrives late may find its goal sealed off by robots already parked at theirs: two
robots standing across a corridor, say, with less room between them than the late one's width.
Whether it gets through then depends on who arrives first, and a scenario where that decides the
outcome measures the arrival order rather than the planner. ``sealed_goals`` finds such goals: on
a grid over the scene's extent (obstacles, starts and waypoints: the arena), a robot's free cells
keep its radius plus ``obstacle_margin_m`` from every obstacle and its radius plus the other's
plus ``robot_margin_m`` from every other robot's final goal, and its goal is sealed when no free
path joins it to its start.

The arena is the scene's bounding box (padded by the largest robot's radius) and its edge counts
as a wall: open corridor ends do not lead round the outside of the walls. Other robots' goals
that already cover a robot's start are left out for it (those cannot park before it has left).

Pure: no I/O. Units: m. Connectivity by ``scipy.ndimage.label``, clearances by the metrics'
signed distances. A "scenario" here is anything with ``robots`` (``RobotSpec``s) and
``obstacles`` (``protocol.Obstacle``s): ``protocol.scenario.Scenario``, or a layout the random
generators are still drawing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from protocol.geometry import obstacle_distances, obstacle_vertices

# The planner's own spacing: each neighbour's footprint grows by its 0.1 m margin, and map
# obstacles keep 0.05 m (the planner's neighbours.margin_m and safety.map_margin_m).
ROBOT_MARGIN_M = 0.1
OBSTACLE_MARGIN_M = 0.05


@dataclass(frozen=True)
class SealedGoal:
    """``robot``'s goal cannot be reached from its start once ``blockers`` (the parked robots
    whose removal alone would open a way; empty when no single one would) stand at theirs."""

    robot: str
    blockers: tuple[str, ...]

    def describe(self) -> str:
        """One line for a person: whose goal, and which parked robots close the way."""
        by = (
            f"; any one of {', '.join(self.blockers)} gone would open a way"
            if self.blockers
            else ""
        )
        return f"{self.robot}'s goal is sealed off once the others stand at theirs{by}"


def _arena(scenario, cell_m: float) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """Grid origin (m), cell centres (n x 2, m) and shape (rows along y, columns along x)."""
    pts = [np.asarray(r.start_xy, float) for r in scenario.robots]
    pts += [np.asarray(w.p, float) for r in scenario.robots for w in r.waypoints]
    for obs in scenario.obstacles:
        if obs.kind == "circle":
            c = np.asarray(obs.c, float)
            pts += [c - obs.r, c + obs.r]
        else:
            pts += list(obstacle_vertices(obs))
    pts = np.asarray(pts)
    pad = max(r.model.radius_m for r in scenario.robots) + OBSTACLE_MARGIN_M + cell_m
    lo, hi = pts.min(axis=0) - pad, pts.max(axis=0) + pad
    nx, ny = np.ceil((hi - lo) / cell_m).astype(int) + 1
    xs, ys = lo[0] + cell_m * np.arange(nx), lo[1] + cell_m * np.arange(ny)
    gx, gy = np.meshgrid(xs, ys)
    return lo, np.column_stack([gx.ravel(), gy.ravel()]), (int(ny), int(nx))


def _labels_near(labels: np.ndarray, lo: np.ndarray, p, cell_m: float, reach_m: float) -> set:
    """The free components (nonzero labels) within ``reach_m`` of point ``p``."""
    ix, iy = np.rint((np.asarray(p, float) - lo) / cell_m).astype(int)
    k = int(np.ceil(reach_m / cell_m))
    win = labels[max(iy - k, 0) : iy + k + 1, max(ix - k, 0) : ix + k + 1]
    return set(np.unique(win[win > 0]).tolist())


def _joined(
    free: np.ndarray, parked: list[np.ndarray], ends, lo: np.ndarray, cell_m: float, reach_m: float
) -> bool:
    """Whether one free component (``free`` minus every ``parked`` disc, boolean grids where
    True is clear of it) comes within ``reach_m`` of both ``ends`` (m)."""
    cells = free.copy()
    for clear in parked:
        cells &= clear
    labels, _ = ndimage.label(cells)
    a, b = (_labels_near(labels, lo, p, cell_m, reach_m) for p in ends)
    return bool(a & b)


def sealed_goals(
    scenario,
    cell_m: float = 0.05,
    robot_margin_m: float = ROBOT_MARGIN_M,
    obstacle_margin_m: float = OBSTACLE_MARGIN_M,
) -> list[SealedGoal]:
    """The robots whose final goal no free path joins to their start once every other robot
    stands at its final goal (see the module docstring); in scenario order."""
    lo, centres, shape = _arena(scenario, cell_m)
    # Clearance (m) of each cell: to the nearest obstacle, or to the arena's edge (a wall).
    hi = centres.max(axis=0)
    wall_m = np.minimum(centres - lo, hi - centres).min(axis=1)
    for obs in scenario.obstacles:
        wall_m = np.minimum(wall_m, obstacle_distances(obs, centres))
    wall_m = wall_m.reshape(shape)
    goals = np.array([r.final_goal for r in scenario.robots])
    radii = np.array([r.model.radius_m for r in scenario.robots])
    grid_xy = centres.reshape(shape + (2,))
    to_goal_m = [np.hypot(*(grid_xy - g).transpose(2, 0, 1)) for g in goals]
    out: list[SealedGoal] = []
    for i, robot in enumerate(scenario.robots):
        free = wall_m >= radii[i] + obstacle_margin_m
        start = np.asarray(robot.start_xy, float)
        parked = {}
        for j in range(len(goals)):
            gap_m = radii[i] + radii[j] + robot_margin_m
            if j != i and np.hypot(*(start - goals[j])) >= gap_m:
                parked[j] = to_goal_m[j] >= gap_m
        # A start or goal just beside a wall: its cells within the goal tolerance count.
        ends, reach_m = (start, goals[i]), robot.goal_tol_m
        if not _joined(free, list(parked.values()), ends, lo, cell_m, reach_m):
            blockers = tuple(
                scenario.robots[j].name
                for j in parked
                if _joined(
                    free, [c for k, c in parked.items() if k != j], ends, lo, cell_m, reach_m
                )
            )
            out.append(SealedGoal(robot.name, blockers))
    return out
