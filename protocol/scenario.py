"""Scenarios: TOML files (``tomllib``) or built-in names, validated into frozen dataclasses.

``load_scenario("default")`` finds ``protocol/scenarios/default.toml``; generated names are
``circle-N`` (and ``circle-N-r<radius>``, ``circle-N-<model>``, ``circle-N-r<radius>-<model>``),
``cross-N``, the seeded random ones ``free-N``, ``free-dense-N``, ``free-mixed-N``,
``random-swap-N`` and ``random-tour-N``, and ``random-mixed-<seed>`` (one random scene of every
model among obstacles per seed, ``-n<N>`` forcing its robot count); any other argument is a path.
The format is documented in ``docs/scenario-format.md``.

Random scenarios are a pure function of their seed: ``load_scenario(name, seed)`` or the name
suffix ``-s<seed>`` (``random-swap-10-s3``; the suffix names one layout completely, so every
process handed that name builds the same one). Without either the seed is 0.

Bad input raises one ``ScenarioError(path, field, expected, got)`` whose ``str`` is one line:
``scenarios/x.toml: robots[2].model: expected one of burger, ...; got 'tank'``.
Pure: imports neither pymunk nor zenoh (an agent process reads its own robot's spec from here).
"""

from __future__ import annotations

import math
import re
import tomllib
import zlib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from protocol import Obstacle, Waypoint
from protocol.errors import ProtocolError
from protocol.geometry import obstacle_distance
from protocol.keys import check_chunk
from protocol.models import MODELS, ModelError, ModelSpec, get_model, with_overrides

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
_CIRCLE = re.compile(r"^circle-(\d+)(?:-r(\d+(?:\.\d+)?))?(?:-([a-z]+))?$")
_CROSS = re.compile(r"^cross-(\d+)$")
_FREE = re.compile(r"^free(?:-(dense|mixed))?-(\d+)(?:-s(\d+))?$")
_SWAP = re.compile(r"^random-swap-(\d+)(?:-s(\d+))?$")
_TOUR = re.compile(r"^random-tour-(\d+)(?:-s(\d+))?$")
_MIXED = re.compile(r"^random-mixed-(\d+)(?:-n(\d+))?$")  # the seed is the name: not in _SEEDED
_SEEDED = (_FREE, _SWAP, _TOUR)  # the generated names whose layout depends on the seed
# Built-in starts keep this clearance to each other (the generator's radius grows to keep it).
START_CLEARANCE_M = 0.5


class ScenarioError(ValueError):
    """A scenario that cannot be used. ``str`` is ``path: field: expected ...; got ...``."""

    def __init__(
        self, path: str, field: str, expected: str, got: Any = None, detail: str | None = None
    ) -> None:
        self.path, self.field, self.expected, self.got = str(path), field, expected, got
        msg = f"{self.path}: {field}: expected {expected}"
        if detail is not None:
            msg += f"; {detail}"
        elif got is not None:
            msg += f"; got {got!r}"
        super().__init__(msg)


@dataclass(frozen=True)
class RobotSpec:
    """One robot: its model (overrides applied), start pose and waypoints (absolute sim times)."""

    name: str
    model: ModelSpec
    start_xy: np.ndarray
    start_yaw_rad: float
    waypoints: tuple[Waypoint, ...]
    goal_tol_m: float

    @property
    def final_goal(self) -> np.ndarray:
        """The last waypoint's position (the start if there are no waypoints), m."""
        return (
            np.asarray(self.waypoints[-1].p, float)
            if self.waypoints
            else np.asarray(self.start_xy, float)
        ).copy()


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. Lengths m, times s; ``source`` is the file path or ``"builtin"``."""

    name: str
    description: str
    duration_s: float
    seed: int
    obstacles: tuple[Obstacle, ...]
    robots: tuple[RobotSpec, ...]
    lidar_noise_m: float = 0.0
    odom_noise_m: float = 0.0
    source: str = "builtin"

    def robot(self, name: str) -> RobotSpec:
        for r in self.robots:
            if r.name == name:
                return r
        raise KeyError(f"scenario {self.name!r} has no robot {name!r}")

    @property
    def robot_names(self) -> list[str]:
        return [r.name for r in self.robots]


# ----------------------------------------------------------------------------------------------
# Loading


def list_scenarios() -> list[tuple[str, str]]:
    """Built-in scenarios as ``(name, description)``, files first, then the generator."""
    out = []
    for path in sorted(SCENARIO_DIR.glob("*.toml")):
        try:
            desc = load_scenario(str(path)).description
        except ScenarioError as e:  # a broken built-in is a bug; show it rather than hide it
            desc = f"(invalid: {e})"
        out.append((path.stem, desc))
    out.append(
        (
            "circle-N",
            circle_description("N", 4.0, "disc")
            + " (any N >= 2; circle-N-r<radius_m>, circle-N-<model> vary it)",
        )
    )
    out.append(("cross-N", cross_description("N", "N/4") + " (N a multiple of 4)"))
    out.append(("free-N", free_description("N", "plain") + " (seeded; 2 <= N <= 40)"))
    out.append(("free-dense-N", free_description("N", "dense") + " (seeded)"))
    out.append(("free-mixed-N", free_description("N", "mixed") + " (seeded)"))
    out.append(("random-swap-N", swap_description("N", SWAP_SIDE_M) + " (seeded)"))
    out.append(("random-tour-N", tour_description("N") + " (seeded)"))
    out.append(
        (
            "random-mixed-N",
            mixed_description("N")
            + f" (N the seed, any integer >= 0; random-mixed-N-n<robots> forces "
            f"{MIXED_ROBOTS[0]}-{MIXED_ROBOTS[1]} robots)",
        )
    )
    return out


def is_random_scenario(name: str) -> bool:
    """Whether the built-in ``name`` is generated from a seed (its layout changes with it).
    A name that already carries ``-s<seed>`` is one fixed layout."""
    for rx in _SEEDED:
        m = rx.match(str(name))
        if m:
            return m.group(rx.groups) is None  # the seed suffix is each pattern's last group
    return False


def seeded_name(name: str, seed: int) -> str:
    """The name of one random scenario's layout for ``seed`` (``free-6`` -> ``free-6-s2``); other
    names are returned as they are."""
    return f"{name}-s{int(seed)}" if is_random_scenario(name) else str(name)


def load_scenario(name_or_path: str, seed: int | None = None) -> Scenario:
    """A built-in name (``default``, ``circle-8``...) or a TOML path -> validated ``Scenario``.

    ``seed`` (an integer >= 0) picks a random scenario's layout (unless the name fixes it with
    ``-s<seed>``) and becomes ``Scenario.seed``, the world's noise seed, for every kind of
    scenario. The same name and seed give the same scenario, bit for bit.
    """
    arg = str(name_or_path)
    if seed is not None and (
        isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0
    ):
        raise ScenarioError(arg, "seed", "an integer >= 0", seed)
    sc = _load(arg, None if seed is None else int(seed))
    return sc if seed is None or sc.seed == seed else replace(sc, seed=int(seed))


def _load(arg: str, seed: int | None) -> Scenario:
    m = _CIRCLE.match(arg)
    if m:
        n = int(m.group(1))
        radius = float(m.group(2)) if m.group(2) else None
        model = m.group(3) or "disc"
        return circle_scenario(n, radius, model, name=arg)
    m = _CROSS.match(arg)
    if m:
        return cross_scenario(int(m.group(1)), name=arg)
    m = _FREE.match(arg)
    if m:
        layout = int(m.group(3)) if m.group(3) is not None else (seed or 0)
        return free_scenario(int(m.group(2)), m.group(1) or "plain", seed=layout, name=arg)
    m = _SWAP.match(arg)
    if m:
        layout = int(m.group(2)) if m.group(2) is not None else (seed or 0)
        return random_swap_scenario(int(m.group(1)), seed=layout, name=arg)
    m = _TOUR.match(arg)
    if m:
        layout = int(m.group(2)) if m.group(2) is not None else (seed or 0)
        return random_tour_scenario(int(m.group(1)), seed=layout, name=arg)
    m = _MIXED.match(arg)
    if m:
        n = int(m.group(2)) if m.group(2) is not None else None
        return random_mixed_scenario(int(m.group(1)), n=n, name=arg)
    if arg.startswith("random-mixed-"):
        raise ScenarioError(
            arg, "name", "random-mixed-<seed> or random-mixed-<seed>-n<N> (seed an integer >= 0)"
        )
    path = Path(arg)
    if not path.suffix and "/" not in arg and (SCENARIO_DIR / f"{arg}.toml").is_file():
        path = SCENARIO_DIR / f"{arg}.toml"
        shown, source = f"scenarios/{arg}.toml", "builtin"
    else:
        shown = source = arg
        if not path.is_file():
            names = ", ".join(n for n, _ in list_scenarios())
            raise ScenarioError(
                arg, "scenario", f"a TOML file or a built-in name ({names})", detail="no such file"
            )
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ScenarioError(shown, "file", "a readable UTF-8 file", detail=str(e)) from None
    return parse_scenario(text, shown, default_name=path.stem, source=source)


def parse_scenario(
    text: str, path: str = "<string>", default_name: str = "scenario", source: str | None = None
) -> Scenario:
    """Parse and validate TOML text; ``path`` names it in error messages (and is the
    ``source`` unless one is given)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        line = re.search(r"line (\d+)", str(e))
        where = f"line {line.group(1)}" if line else "toml"
        raise ScenarioError(path, where, "valid TOML", detail=str(e)) from None
    sc = _Parser(path).scenario(doc, default_name)
    return sc if source is None else replace(sc, source=source)


# ----------------------------------------------------------------------------------------------
# Generators


def circle_description(n, radius_m: float, model: str) -> str:
    return (
        f"{n} {model} robots on a circle of radius {radius_m:g} m, each to its antipode "
        f"(exactly symmetric), no obstacles"
    )


def circle_radius_for(n: int, robot_radius_m: float, min_radius_m: float = 4.0) -> float:
    """Smallest circle radius >= ``min_radius_m`` keeping neighbours START_CLEARANCE_M apart."""
    chord = 2 * robot_radius_m + START_CLEARANCE_M
    need = chord / (2 * math.sin(math.pi / n))
    return max(min_radius_m, math.ceil(need * 10) / 10)


def circle_scenario(
    n: int,
    radius_m: float | None = None,
    model: str = "disc",
    name: str | None = None,
    duration_s: float | None = None,
) -> Scenario:
    """``n`` robots evenly on a circle, each to its antipode.

    ``radius_m`` None: 4 m, enlarged for large ``n`` so neighbours start >= 0.5 m apart.
    Starts are ``R (cos 2 pi i/n, sin 2 pi i/n)`` and goals exactly their negation; each robot
    faces the centre. The layout is exactly symmetric in floating point, not just to rounding:
    for even ``n`` robot ``i + n/2`` starts at exactly ``-start[i]`` (so its goal is robot ``i``'s
    start, bit for bit), and for ``n`` divisible by 4 each quarter is the previous one turned by
    exactly 90 degrees. Symmetric scenes are where reciprocal methods jam, so no jitter.
    """
    name = name or f"circle-{n}"
    if n < 2:
        raise ScenarioError(name, "N", "at least 2 robots", n)
    spec = _model(name, model)
    radius = circle_radius_for(n, spec.radius_m) if radius_m is None else float(radius_m)
    if not radius > 0:
        raise ScenarioError(name, "radius", "a radius > 0 m", radius)
    starts = _symmetric_ring(n, radius)
    robots = tuple(
        RobotSpec(
            name=f"r{i}",
            model=spec,
            start_xy=starts[i].copy(),
            start_yaw_rad=float(math.atan2(-starts[i, 1], -starts[i, 0])),
            waypoints=(Waypoint(p=-starts[i]),),
            goal_tol_m=spec.goal_tol_m,
        )
        for i in range(n)
    )
    # Straight across at v_max plus generous slack for the crowd in the middle.
    dur = duration_s or max(30.0, math.ceil(2 * radius / spec.v_max_mps * 3 + 10))
    _Parser(name).check_robot_layout(robots, ())
    return Scenario(
        name=name,
        description=circle_description(n, radius, model),
        duration_s=float(dur),
        seed=0,
        obstacles=(),
        robots=robots,
    )


def jitter_starts(scenario: Scenario, jitter_m: float, seed: int) -> Scenario:
    """``scenario`` with every start moved by an offset drawn uniformly from the square
    ``[-jitter_m, jitter_m]^2`` (seeded: the same seed gives the same offsets); goals, waypoints
    and yaws stay. The name gets ``-j<seed>``. A symmetric scene run once says how the planner
    does when the symmetry holds exactly, which no fleet keeps: a few centimetres of jitter
    measure the spread a real fleet would see. Raises ``ScenarioError`` when the moved starts
    overlap each other or an obstacle."""
    try:
        jit = float(jitter_m)
    except (TypeError, ValueError):
        jit = math.nan
    if not (math.isfinite(jit) and jit >= 0.0):
        raise ScenarioError(scenario.name, "jitter", "a distance >= 0 m", jitter_m)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ScenarioError(scenario.name, "seed", "an integer >= 0", seed)
    name = f"{scenario.name}-j{int(seed)}"
    offsets = _rng("jitter", int(seed)).uniform(-jit, jit, (len(scenario.robots), 2))
    robots = tuple(
        replace(r, start_xy=np.asarray(r.start_xy, float) + off)
        for r, off in zip(scenario.robots, offsets, strict=True)
    )
    _Parser(name).check_robot_layout(robots, scenario.obstacles)
    return replace(scenario, name=name, robots=robots)


def _symmetric_ring(n: int, radius_m: float) -> np.ndarray:
    """``n`` points evenly on a circle from angle 0, using exact rotations where they exist."""
    if n % 4 == 0:
        q = n // 4
        th = 2 * math.pi * np.arange(q) / n
        quarter = radius_m * np.c_[np.cos(th), np.sin(th)]
        quarter[0] = (radius_m, 0.0)
        turns = [quarter]
        for _ in range(3):  # (x, y) -> (-y, x): exact in floating point
            turns.append(np.c_[-turns[-1][:, 1], turns[-1][:, 0]])
        return np.vstack(turns)
    if n % 2 == 0:
        th = 2 * math.pi * np.arange(n // 2) / n
        half = radius_m * np.c_[np.cos(th), np.sin(th)]
        return np.vstack([half, -half])
    th = 2 * math.pi * np.arange(n) / n
    return radius_m * np.c_[np.cos(th), np.sin(th)]


def _model(name: str, model: str) -> ModelSpec:
    try:
        return get_model(model)
    except ModelError as e:
        raise ScenarioError(name, "model", e.expected, model) from None


def _duration(robots, factor: float = 2.5, slack_s: float = 5.0) -> float:
    """``factor`` x the slowest straight-line time through the waypoints, plus ``slack_s`` for
    turning on the spot and accelerating; rounded up to 5 s."""
    worst = 0.0
    for r in robots:
        pts = [np.asarray(r.start_xy, float)] + [np.asarray(w.p, float) for w in r.waypoints]
        length = sum(float(np.hypot(*(b - a))) for a, b in zip(pts, pts[1:], strict=False))
        worst = max(worst, length / r.model.v_max_mps)
    return float(5 * math.ceil((factor * worst + slack_s) / 5))


def _rng(kind: str, seed: int) -> np.random.Generator:
    # One stream per generator kind, so free-6-s1 and random-swap-6-s1 are unrelated.
    return np.random.default_rng([int(seed), zlib.crc32(kind.encode())])


def _sample_free(
    rng: np.random.Generator,
    placed: np.ndarray,
    radii: np.ndarray,
    radius_m: float,
    propose,
    tries: int = 2000,
) -> np.ndarray | None:
    """A point from ``propose(rng)`` whose disc keeps START_CLEARANCE_M from every placed disc
    (``placed`` k x 2, ``radii`` k); None if ``tries`` proposals all failed."""
    for _ in range(tries):
        p = propose(rng)
        if p is None:
            continue
        if placed.size == 0:
            return p
        gap = np.hypot(*(placed - p).T) - radii - radius_m
        if gap.min() >= START_CLEARANCE_M:
            return p
    return None


# The paper's obstacle-free runs: random starts and yaws in +-10 m. Goals are random too, at a
# moderate distance (turtlebots do 0.22 m/s) and biased towards the middle so paths cross.
FREE_VARIANTS = {
    # variant: (half side of the square, m; goal distance range, m; models in turn)
    "plain": (10.0, (4.0, 8.0), ("burger",)),
    "dense": (3.0, (3.0, 5.0), ("burger",)),
    "mixed": (10.0, (4.0, 8.0), ("burger", "waffle")),
}
FREE_MAX_ROBOTS = 40


def free_description(n, variant: str) -> str:
    half, (d0, d1), models = FREE_VARIANTS[variant]
    who = " and ".join(f"{m}s" for m in models) + (" alternating" if len(models) > 1 else "")
    return (
        f"{n} turtlebots ({who}) with random starts, yaws and goals in +-{half:g} m "
        f"({d0:g}-{d1:g} m trips), no obstacles"
    )


def free_scenario(
    n: int, variant: str = "plain", seed: int = 0, name: str | None = None
) -> Scenario:
    """The paper's obstacle-free experiment: ``n`` turtlebots, random starts in a square, random
    whole-degree yaws (as the paper drew them), random goals ``d`` m away, all from ``seed``.

    ``variant``: ``plain`` (burgers, +-10 m), ``dense`` (burgers, +-3 m), ``mixed`` (burgers
    and waffles alternating, +-10 m). Starts and goals each keep START_CLEARANCE_M between discs.
    """
    name = name or (f"free-{n}" if variant == "plain" else f"free-{variant}-{n}")
    if variant not in FREE_VARIANTS:
        raise ScenarioError(name, "variant", _one_of(FREE_VARIANTS), variant)
    if not 2 <= n <= FREE_MAX_ROBOTS:
        raise ScenarioError(name, "N", f"2 to {FREE_MAX_ROBOTS} robots", n)
    half, (d_min, d_max), models = FREE_VARIANTS[variant]
    rng = _rng(f"free-{variant}", seed)
    specs = [_model(name, models[i % len(models)]) for i in range(n)]
    starts, goals = np.zeros((0, 2)), np.zeros((0, 2))
    radii = np.zeros(0)
    robots = []
    for i, spec in enumerate(specs):
        r = spec.radius_m
        lim = half - r  # the whole disc inside the square

        def start_at(g, lim=lim):
            return g.uniform(-lim, lim, 2)

        s = _sample_free(rng, starts, radii, r, start_at)

        def goal_from(g, s=s, lim=lim):
            # Heading towards the middle +-60 deg keeps goals inside and paths crossing.
            d = g.uniform(d_min, d_max)
            th = math.atan2(-s[1], -s[0]) + g.uniform(-math.pi / 3, math.pi / 3)
            p = s + d * np.array([math.cos(th), math.sin(th)])
            return p if np.all(np.abs(p) <= lim) else None

        gl = None if s is None else _sample_free(rng, goals, radii, r, goal_from)
        if s is None or gl is None:
            raise ScenarioError(
                name,
                "N",
                f"robots that fit in +-{half:g} m with {START_CLEARANCE_M:g} m between them",
                n,
            )
        yaw = math.radians(int(rng.integers(0, 360)))
        robots.append(
            RobotSpec(
                name=f"{spec.name}{i}",
                model=spec,
                start_xy=s,
                start_yaw_rad=yaw,
                waypoints=(Waypoint(p=gl),),
                goal_tol_m=spec.goal_tol_m,
            )
        )
        starts, goals = np.vstack([starts, s]), np.vstack([goals, gl])
        radii = np.append(radii, r)
    robots = tuple(robots)
    _Parser(name).check_robot_layout(robots, ())
    return Scenario(
        name=name,
        description=free_description(n, variant) + f", seed {seed}",
        duration_s=_duration(robots),
        seed=int(seed),
        obstacles=(),
        robots=robots,
    )


SWAP_SIDE_M = 10.0
SWAP_MIN_TRIP_M = 3.0


def swap_description(n, side_m: float) -> str:
    return (
        f"{n} discs with random non-overlapping starts and goals in a {side_m:g} x {side_m:g}"
        f" m square, trips >= {SWAP_MIN_TRIP_M:g} m, no obstacles"
    )


def random_swap_scenario(
    n: int, seed: int = 0, side_m: float = SWAP_SIDE_M, name: str | None = None
) -> Scenario:
    """The literature's random swap: ``n`` discs, starts and goals drawn uniformly in a square
    of ``side_m`` (the whole disc inside), each set keeping START_CLEARANCE_M between discs, every
    trip at least SWAP_MIN_TRIP_M long; all from ``seed``."""
    name = name or f"random-swap-{n}"
    if n < 2:
        raise ScenarioError(name, "N", "at least 2 robots", n)
    spec = _model(name, "disc")
    lim = 0.5 * side_m - spec.radius_m
    rng = _rng("random-swap", seed)
    starts, goals = np.zeros((0, 2)), np.zeros((0, 2))
    radii = np.zeros(0)
    for _ in range(n):
        s = _sample_free(rng, starts, radii, spec.radius_m, lambda g: g.uniform(-lim, lim, 2))

        def goal_for(g, s=s):
            p = g.uniform(-lim, lim, 2)
            return p if np.hypot(*(p - s)) >= SWAP_MIN_TRIP_M else None

        gl = None if s is None else _sample_free(rng, goals, radii, spec.radius_m, goal_for)
        if s is None or gl is None:
            raise ScenarioError(
                name,
                "N",
                f"discs that fit in {side_m:g} x {side_m:g} m with "
                f"{START_CLEARANCE_M:g} m between them",
                n,
            )
        starts, goals = np.vstack([starts, s]), np.vstack([goals, gl])
        radii = np.append(radii, spec.radius_m)
    robots = tuple(
        RobotSpec(
            name=f"r{i}",
            model=spec,
            start_xy=starts[i].copy(),
            start_yaw_rad=float(math.atan2(*(goals[i] - starts[i])[::-1])),
            waypoints=(Waypoint(p=goals[i].copy()),),
            goal_tol_m=spec.goal_tol_m,
        )
        for i in range(n)
    )
    _Parser(name).check_robot_layout(robots, ())
    return Scenario(
        name=name,
        description=swap_description(n, side_m) + f", seed {seed}",
        duration_s=_duration(robots, slack_s=10.0),
        seed=int(seed),
        obstacles=(),
        robots=robots,
    )


# random-tour-N, the cost bench's family: the density of random-swap-10 (10 discs in 10 x 10 m)
# at every N, so each robot has about as many neighbours whatever the fleet's size, and routes
# long enough that no robot is done within the bench's 20 sim s.
TOUR_AREA_PER_ROBOT_M2 = 10.0
TOUR_MIN_SIDE_M = 6.0  # below it (N < 4) a leg of TOUR_LEG_M[0] would not fit everywhere
TOUR_LEGS = 8
TOUR_LEG_M = (3.0, 6.0)


def tour_side_m(n: int) -> float:
    """The side of random-tour-N's square, m: sqrt(TOUR_AREA_PER_ROBOT_M2 n), at least
    TOUR_MIN_SIDE_M."""
    return max(TOUR_MIN_SIDE_M, math.sqrt(TOUR_AREA_PER_ROBOT_M2 * n))


def tour_description(n, side_m: float | None = None) -> str:
    side = (
        f"{side_m:.2f} m"
        if side_m is not None
        else f"sqrt({TOUR_AREA_PER_ROBOT_M2:g} N) m, at least {TOUR_MIN_SIDE_M:g} m"
    )
    return (
        f"{n} discs at one per {TOUR_AREA_PER_ROBOT_M2:g} m^2 (a square of side {side}), each "
        f"through {TOUR_LEGS} random waypoints {TOUR_LEG_M[0]:g}-{TOUR_LEG_M[1]:g} m apart, "
        "no obstacles"
    )


def random_tour_scenario(n: int, seed: int = 0, name: str | None = None) -> Scenario:
    """Random swaps at a fixed density, chained: ``n`` discs in a square of side
    ``tour_side_m(n)`` (the whole disc inside), each through TOUR_LEGS waypoints, every leg
    TOUR_LEG_M long; the starts and each round of waypoints (all robots' k-th) keep
    START_CLEARANCE_M between discs, like random swap's starts and goals; all from ``seed``."""
    name = name or f"random-tour-{n}"
    if n < 2:
        raise ScenarioError(name, "N", "at least 2 robots", n)
    spec = _model(name, "disc")
    side = tour_side_m(n)
    lim = 0.5 * side - spec.radius_m
    lo, hi = TOUR_LEG_M
    rng = _rng("random-tour", seed)
    radii = np.full(n, spec.radius_m)
    rounds: list[np.ndarray] = []  # the starts, then each round of waypoints, n x 2
    for k in range(TOUR_LEGS + 1):
        placed = np.zeros((0, 2))
        for i in range(n):

            def propose(g, prev=rounds[-1][i] if k else None):
                p = g.uniform(-lim, lim, 2)
                return p if prev is None or lo <= np.hypot(*(p - prev)) <= hi else None

            p = _sample_free(rng, placed, radii[: len(placed)], spec.radius_m, propose)
            if p is None:
                raise ScenarioError(
                    name,
                    "N",
                    f"discs that fit in {side:.2f} x {side:.2f} m with {START_CLEARANCE_M:g} m "
                    "between them",
                    n,
                )
            placed = np.vstack([placed, p])
        rounds.append(placed)
    robots = tuple(
        RobotSpec(
            name=f"r{i}",
            model=spec,
            start_xy=rounds[0][i].copy(),
            start_yaw_rad=float(math.atan2(*(rounds[1][i] - rounds[0][i])[::-1])),
            waypoints=tuple(Waypoint(p=r[i].copy()) for r in rounds[1:]),
            goal_tol_m=spec.goal_tol_m,
        )
        for i in range(n)
    )
    _Parser(name).check_robot_layout(robots, ())
    return Scenario(
        name=name,
        description=tour_description(n, side) + f", seed {seed}",
        duration_s=_duration(robots, slack_s=10.0),
        seed=int(seed),
        obstacles=(),
        robots=robots,
    )


# random-mixed-<seed>, the stress bench's family: one crowded, cluttered scene per seed with
# every model in it. The layout is kept only when no robot's goal is sealed off once the others
# stand at theirs (the check of ``drho-world scenarios --check``); otherwise the next attempt, a
# seed derived from the same one, is drawn, so a name still gives one layout.
MIXED_ROBOTS = (8, 24)  # robots, inclusive; every model at least once
MIXED_OBSTACLES = (0, 20)  # boxes, circles and walls, inclusive
MIXED_AREA_PER_ROBOT_M2 = 6.0  # arena area per robot...
MIXED_AREA_PER_OBSTACLE_M2 = 3.0  # ...and per obstacle (side = sqrt of the sum)
MIXED_MIN_SIDE_M = 8.0
MIXED_OBSTACLE_GAP_M = 1.1  # between obstacles' bounding circles: a neo (0.8 m) passes any gap
MIXED_START_OBSTACLE_M = 0.5  # a start's clearance to obstacles beyond the robot's radius
MIXED_GOAL_OBSTACLE_M = 0.3  # a goal's
MIXED_TRIP_M = (2.0, 3.0)  # shortest trip of a ground robot, of a fast one (aerial, disc)
MIXED_TRIP_MAX_S = 20.0  # longest trip, in s at the model's v_max (caps the turtlebots' trips)
MIXED_ATTEMPTS = 64


def mixed_side_m(n_robots: int, n_obstacles: int) -> float:
    """The side of random-mixed's square arena, m: sqrt(6 m^2 per robot + 3 m^2 per obstacle),
    at least MIXED_MIN_SIDE_M."""
    area = MIXED_AREA_PER_ROBOT_M2 * n_robots + MIXED_AREA_PER_OBSTACLE_M2 * n_obstacles
    return max(MIXED_MIN_SIDE_M, math.sqrt(area))


def mixed_description(seed="N", n=None, n_obs=None, side_m: float | None = None) -> str:
    lo, hi = MIXED_ROBOTS
    robots = f"{lo}-{hi}" if n is None else str(n)
    obstacles = f"{MIXED_OBSTACLES[0]}-{MIXED_OBSTACLES[1]}" if n_obs is None else str(n_obs)
    arena = "a square arena" if side_m is None else f"a {side_m:.1f} x {side_m:.1f} m arena"
    return (
        f"{robots} robots of all five models and {obstacles} obstacles (boxes, circles, walls) "
        f"in {arena}, random starts and goals, every goal reachable, seed {seed}"
    )


def _mixed_obstacle(rng: np.random.Generator, lim_m: float) -> tuple[Obstacle, float]:
    """One random obstacle inside ``+-lim_m`` and its bounding radius, m."""
    c = rng.uniform(-lim_m, lim_m, 2)
    kind = ("box", "circle", "wall")[int(rng.integers(0, 3))]
    if kind == "circle":
        r = float(rng.uniform(0.15, 0.5))
        return Obstacle("circle", c=c, r=r), r
    yaw = float(rng.uniform(0.0, math.pi))
    if kind == "box":
        half = 0.5 * rng.uniform(0.3, 1.2, 2)
    else:  # a wall: a thin box 1-3 m long
        half = np.array([0.5 * rng.uniform(1.0, 3.0), 0.5 * DEFAULT_WALL_THICKNESS_M])
    return Obstacle("box", c=c, half=half, yaw=yaw), float(np.hypot(*half))


def _mixed_layout(
    rng: np.random.Generator, n: int, n_obs: int, side_m: float, name: str
) -> tuple[tuple[Obstacle, ...], tuple[RobotSpec, ...]] | None:
    """One attempt at a random-mixed layout; None when something did not fit."""
    half_side = 0.5 * side_m
    obstacles: list[Obstacle] = []
    bounds: list[tuple[np.ndarray, float]] = []
    for _ in range(n_obs):
        for _ in range(200):
            obs, r = _mixed_obstacle(rng, half_side - 0.5)
            if all(np.hypot(*(obs.c - c)) - r - rc >= MIXED_OBSTACLE_GAP_M for c, rc in bounds):
                obstacles.append(obs)
                bounds.append((obs.c, r))
                break
        else:
            return None
    kinds = list(MODELS)
    picks = kinds + [kinds[int(k)] for k in rng.integers(0, len(kinds), n - len(kinds))]
    order = rng.permutation(n)
    specs = [_model(name, picks[int(k)]) for k in order]

    def clear_of_obstacles(p, need_m: float) -> bool:
        return all(obstacle_distance(o, p) >= need_m for o in obstacles)

    starts, goals, radii = np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)
    robots = []
    for i, spec in enumerate(specs):
        r = spec.radius_m
        lim = half_side - r
        fast = spec.kind != "diff"
        d_min = MIXED_TRIP_M[1] if fast else MIXED_TRIP_M[0]
        d_max = MIXED_TRIP_MAX_S * spec.v_max_mps

        def start_at(g, lim=lim, r=r):
            p = g.uniform(-lim, lim, 2)
            return p if clear_of_obstacles(p, r + MIXED_START_OBSTACLE_M) else None

        s = _sample_free(rng, starts, radii, r, start_at, tries=500)
        if s is None:
            return None

        def goal_for(g, s=s, lim=lim, r=r, d_min=d_min, d_max=d_max):
            p = g.uniform(-lim, lim, 2)
            d = float(np.hypot(*(p - s)))
            ok = d_min <= d <= d_max and clear_of_obstacles(p, r + MIXED_GOAL_OBSTACLE_M)
            return p if ok else None

        gl = _sample_free(rng, goals, radii, r, goal_for, tries=500)
        if gl is None:
            return None
        robots.append(
            RobotSpec(
                name=f"{spec.name}{i}",
                model=spec,
                start_xy=s,
                start_yaw_rad=float(math.atan2(*(gl - s)[::-1])),
                waypoints=(Waypoint(p=gl),),
                goal_tol_m=spec.goal_tol_m,
            )
        )
        starts, goals = np.vstack([starts, s]), np.vstack([goals, gl])
        radii = np.append(radii, r)
    return tuple(obstacles), tuple(robots)


def mixed_sealed(robots, obstacles) -> list[str]:
    """The robots (names) whose goal no free path joins to their start once every other robot
    stands at its goal (``protocol.reachability.sealed_goals``, the planner's margins)."""
    from types import SimpleNamespace

    from protocol.reachability import sealed_goals

    layout = SimpleNamespace(robots=list(robots), obstacles=list(obstacles))
    return [s.robot for s in sealed_goals(layout)]


def random_mixed_scenario(seed: int = 0, n: int | None = None, name: str | None = None) -> Scenario:
    """One random scene of ``seed``: MIXED_ROBOTS robots (``n`` forces the count) of every
    model, MIXED_OBSTACLES boxes, circles and walls (bounding circles MIXED_OBSTACLE_GAP_M
    apart), in a square of side ``mixed_side_m`` centred on the origin (no walls round it; the
    whole discs inside). Starts keep START_CLEARANCE_M between discs and MIXED_START_OBSTACLE_M
    from obstacles beyond the robot's radius; goals START_CLEARANCE_M between discs and
    MIXED_GOAL_OBSTACLE_M from obstacles; a trip is 2 m (turtlebots) or 3 m (the others) up to
    MIXED_TRIP_MAX_S at the model's v_max. The counts come from ``seed``; the layout from
    attempt k = 0, 1, ... of it, the first whose goals are all reachable (``mixed_sealed``)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ScenarioError(name or "random-mixed", "seed", "an integer >= 0", seed)
    seed = int(seed)
    name = name or (f"random-mixed-{seed}" if n is None else f"random-mixed-{seed}-n{n}")
    lo, hi = MIXED_ROBOTS
    counts = _rng("random-mixed", seed)
    n_drawn = int(counts.integers(lo, hi + 1))
    n_obs = int(counts.integers(MIXED_OBSTACLES[0], MIXED_OBSTACLES[1] + 1))
    if n is None:
        n = n_drawn
    elif isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not lo <= n <= hi:
        raise ScenarioError(name, "N", f"{lo} to {hi} robots", n)
    n = int(n)
    side = mixed_side_m(n, n_obs)
    crc = zlib.crc32(b"random-mixed")
    for attempt in range(MIXED_ATTEMPTS):
        rng = np.random.default_rng([seed, crc, n, attempt + 1])
        layout = _mixed_layout(rng, n, n_obs, side, name)
        if layout is not None and not mixed_sealed(layout[1], layout[0]):
            break
    else:
        raise ScenarioError(
            name, "seed", f"a layout with every goal reachable in {MIXED_ATTEMPTS} attempts", seed
        )
    obstacles, robots = layout
    _Parser(name).check_robot_layout(robots, obstacles)
    return Scenario(
        name=name,
        description=mixed_description(seed, n, n_obs, side),
        duration_s=_duration(robots, factor=3.0, slack_s=10.0),
        seed=seed,
        obstacles=obstacles,
        robots=robots,
    )


# The literature's cross: 3 m corridors (between wall faces) with arms reaching 10 m from the
# centre; the walls are 0.1 m thick, like intersection-4's.
CROSS_HALF_WIDTH_M = 1.5
CROSS_ARM_M = 10.0
CROSS_WALL_M = 0.1
CROSS_START_M = 7.0  # the first row's distance from the centre
CROSS_LANE_M = 0.6  # lateral offset of the two lanes
CROSS_ROW_M = 1.2  # between rows further out


def cross_walls(
    half_width_m: float = CROSS_HALF_WIDTH_M,
    arm_m: float = CROSS_ARM_M,
    thickness_m: float = CROSS_WALL_M,
) -> tuple[Obstacle, ...]:
    """The 8 walls (axis-aligned boxes) of a plus-shaped junction: corridors ``2 half_width_m``
    wide between the wall faces, arms reaching ``arm_m`` from the centre. Each corner is an L
    of two boxes; the four corners are exact mirror images."""
    hw, t, a = half_width_m, thickness_m, arm_m
    if not (hw > 0 and t > 0 and a > hw + t):
        raise ValueError(
            "cross_walls: need half_width > 0, thickness > 0, arm > half_width + thickness"
        )
    along = (np.array([0.5 * (hw + a), hw + 0.5 * t]), np.array([0.5 * (a - hw), 0.5 * t]))
    across = (np.array([hw + 0.5 * t, 0.5 * (hw + t + a)]), np.array([0.5 * t, 0.5 * (a - hw - t)]))
    out = []
    for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
        flip = np.array([sx, sy], float)
        for c, half in (along, across):
            out.append(Obstacle("box", c=c * flip, half=half.copy(), yaw=0.0))
    return tuple(out)


def cross_description(n, per_arm) -> str:
    return (
        f"{n} discs, {per_arm} per arm of a cross of 3 m corridors (walls) with 10 m arms, "
        f"each to the point opposite its start"
    )


def cross_scenario(n: int = 8, name: str | None = None) -> Scenario:
    """``n`` discs (a multiple of 4), ``n/4`` per arm of a walled cross, in two lanes and rows
    from CROSS_START_M outwards; each goes to its start's antipode in the opposite arm, so every
    path meets the others in the junction. Exactly 4-fold symmetric (90 degree turns)."""
    name = name or f"cross-{n}"
    if n < 4 or n % 4:
        raise ScenarioError(name, "N", "a multiple of 4 (robots per arm x 4 arms)", n)
    k = n // 4
    spec = _model(name, "disc")
    arm = []  # the east arm's starts; the others are turns of it
    for j in range(k):
        d = CROSS_START_M + CROSS_ROW_M * (j // 2)
        lane = CROSS_LANE_M if j % 2 == 0 else -CROSS_LANE_M
        if k % 2 and j == k - 1:
            lane = 0.0  # an odd last one takes the middle of its row
        arm.append((d, lane))
    if arm[-1][0] > CROSS_ARM_M - spec.radius_m - START_CLEARANCE_M:
        raise ScenarioError(name, "N", f"at most {4 * 2 * 3} discs (3 rows per arm)", n)
    east = np.array(arm, float)
    quarters = [east]
    for _ in range(3):
        quarters.append(np.c_[-quarters[-1][:, 1], quarters[-1][:, 0]])
    starts = np.vstack(quarters)
    robots = tuple(
        RobotSpec(
            name=f"r{i}",
            model=spec,
            start_xy=starts[i].copy(),
            start_yaw_rad=float(math.atan2(-starts[i, 1], -starts[i, 0])),
            waypoints=(Waypoint(p=-starts[i]),),
            goal_tol_m=spec.goal_tol_m,
        )
        for i in range(n)
    )
    obstacles = cross_walls()
    _Parser(name).check_robot_layout(robots, obstacles)
    return Scenario(
        name=name,
        description=cross_description(n, k),
        duration_s=_duration(robots, slack_s=10.0),
        seed=0,
        obstacles=obstacles,
        robots=robots,
    )


# ----------------------------------------------------------------------------------------------
# Geometry used by validation (pure numpy; the world's physics does the real thing)


def polygon_problem(pts: np.ndarray) -> str | None:
    """Why ``pts`` (k x 2) is not a simple convex polygon, or None if it is."""
    k = len(pts)
    if k < 3:
        return f"{k} points"
    edges = np.roll(pts, -1, axis=0) - pts
    if np.any(np.hypot(edges[:, 0], edges[:, 1]) < 1e-9):
        return "repeated consecutive points"
    nxt = np.roll(edges, -1, axis=0)
    cross = edges[:, 0] * nxt[:, 1] - edges[:, 1] * nxt[:, 0]
    scale = float(np.max(np.abs(pts))) ** 2 + 1e-12
    tol = 1e-12 * scale
    if np.any(cross > tol) and np.any(cross < -tol):
        return "non-convex (turns both ways)"
    if not np.any(np.abs(cross) > tol):
        return "degenerate (all points collinear)"
    # Same-sign turns can still wind more than once (a star): the turning must total 2 pi.
    turn = np.arctan2(cross, np.einsum("ij,ij->i", edges, nxt))
    if abs(abs(turn.sum()) - 2 * math.pi) > 1e-6:
        return "self-intersecting"
    return None


# ----------------------------------------------------------------------------------------------
# The parser/validator


_TOP_KEYS = (
    "name",
    "description",
    "duration_s",
    "seed",
    "lidar_noise_m",
    "odom_noise_m",
    "obstacles",
    "robots",
)
_OBSTACLE_KEYS = {
    "circle": ("kind", "center", "radius"),
    "box": ("kind", "center", "size", "yaw_deg"),
    "polygon": ("kind", "points"),
    "wall": ("kind", "from", "to", "thickness"),
}
_ROBOT_KEYS = ("name", "model", "start", "yaw_deg", "goal", "waypoints", "goal_tol_m", "overrides")
_WAYPOINT_KEYS = ("p", "t", "v")
DEFAULT_WALL_THICKNESS_M = 0.1


def _one_of(options) -> str:
    return "one of " + ", ".join(options)


class _Parser:
    def __init__(self, path: str) -> None:
        self.path = path
        self.goal_shorthand: set[str] = set()  # robots given as `goal = [x, y]`

    def fail(self, field: str, expected: str, got: Any = None, detail: str | None = None):
        raise ScenarioError(self.path, field, expected, got, detail)

    # -- typed getters --------------------------------------------------------------------

    def table(self, value, where: str) -> dict:
        if not isinstance(value, dict):
            self.fail(where, "a table", type(value).__name__)
        return value

    def keys(self, tbl: dict, allowed, where: str) -> None:
        for k in tbl:
            if k not in allowed:
                self.fail(
                    f"{where}{k}" if where.endswith(".") or not where else f"{where}.{k}",
                    f"a known key ({_one_of(allowed)})",
                    detail=f"got unknown key {k!r}",
                )

    def number(
        self,
        value,
        where: str,
        minimum: float | None = None,
        strict: bool = False,
    ) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(where, "a number", value)
        x = float(value)
        if not math.isfinite(x):
            self.fail(where, "a finite number", value)
        if minimum is not None and (x < minimum or (strict and x == minimum)):
            self.fail(where, f"a number {'>' if strict else '>='} {minimum:g}", value)
        return x

    def vec2(self, value, where: str) -> np.ndarray:
        if (
            not isinstance(value, list)
            or len(value) != 2
            or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value)
        ):
            self.fail(where, "[x, y] (two numbers, m)", value)
        out = np.array(value, dtype=float)
        if not np.all(np.isfinite(out)):
            self.fail(where, "finite numbers", value)
        return out

    def string(self, value, where: str) -> str:
        if not isinstance(value, str):
            self.fail(where, "a string", value)
        return value

    # -- sections -------------------------------------------------------------------------

    def scenario(self, doc: dict, default_name: str) -> Scenario:
        self.keys(doc, _TOP_KEYS, "")
        name = self.string(doc.get("name", default_name), "name")
        description = self.string(doc.get("description", ""), "description")
        duration = self.number(doc.get("duration_s", 60.0), "duration_s", 0.0, strict=True)
        seed = doc.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            self.fail("seed", "an integer >= 0", seed)
        lidar_noise = self.number(doc.get("lidar_noise_m", 0.0), "lidar_noise_m", 0.0)
        odom_noise = self.number(doc.get("odom_noise_m", 0.0), "odom_noise_m", 0.0)
        raw_obs = doc.get("obstacles", [])
        if not isinstance(raw_obs, list):
            self.fail("obstacles", "an array of tables ([[obstacles]])", type(raw_obs).__name__)
        obstacles = tuple(self.obstacle(o, f"obstacles[{i}]") for i, o in enumerate(raw_obs))
        raw_robots = doc.get("robots", [])
        if not isinstance(raw_robots, list) or not raw_robots:
            self.fail("robots", "at least one [[robots]] table", detail="got none")
        robots = tuple(self.robot(r, f"robots[{i}]") for i, r in enumerate(raw_robots))
        self.check_robot_layout(robots, obstacles)
        return Scenario(
            name=name,
            description=description,
            duration_s=duration,
            seed=seed,
            obstacles=obstacles,
            robots=robots,
            lidar_noise_m=lidar_noise,
            odom_noise_m=odom_noise,
            source=self.path,
        )

    def obstacle(self, raw, where: str) -> Obstacle:
        tbl = self.table(raw, where)
        kind = tbl.get("kind")
        if kind not in _OBSTACLE_KEYS:
            self.fail(f"{where}.kind", _one_of(_OBSTACLE_KEYS), kind)
        self.keys(tbl, _OBSTACLE_KEYS[kind], where)
        for k in _OBSTACLE_KEYS[kind]:
            if k not in tbl and k not in ("yaw_deg", "thickness"):
                self.fail(f"{where}.{k}", f"a value (required for a {kind})", detail="missing")
        if kind == "circle":
            return Obstacle(
                "circle",
                c=self.vec2(tbl["center"], f"{where}.center"),
                r=self.number(tbl["radius"], f"{where}.radius", 0.0, strict=True),
            )
        if kind == "box":
            size = self.vec2(tbl["size"], f"{where}.size")
            if np.any(size <= 0):
                self.fail(f"{where}.size", "[width, height] > 0 (m)", tbl["size"])
            yaw = math.radians(self.number(tbl.get("yaw_deg", 0.0), f"{where}.yaw_deg"))
            return Obstacle(
                "box", c=self.vec2(tbl["center"], f"{where}.center"), half=0.5 * size, yaw=yaw
            )
        if kind == "wall":
            a = self.vec2(tbl["from"], f"{where}.from")
            b = self.vec2(tbl["to"], f"{where}.to")
            thick = self.number(
                tbl.get("thickness", DEFAULT_WALL_THICKNESS_M),
                f"{where}.thickness",
                0.0,
                strict=True,
            )
            length = float(np.hypot(*(b - a)))
            if length <= 0:
                self.fail(f"{where}.to", "a point different from 'from'", tbl["to"])
            # A wall is a box along the segment, its ends flush with the given points.
            return Obstacle(
                "box",
                c=0.5 * (a + b),
                half=np.array([0.5 * length, 0.5 * thick]),
                yaw=math.atan2(b[1] - a[1], b[0] - a[0]),
            )
        pts_raw = tbl["points"]
        if not isinstance(pts_raw, list) or not 3 <= len(pts_raw) <= 64:
            self.fail(f"{where}.points", "3 to 64 points [[x, y], ...]", pts_raw)
        pts = np.array([self.vec2(p, f"{where}.points[{j}]") for j, p in enumerate(pts_raw)])
        problem = polygon_problem(pts)
        if problem:
            self.fail(f"{where}.points", "a convex, simple polygon", detail=f"got {problem}")
        return Obstacle("polygon", pts=pts)

    def robot(self, raw, where: str) -> RobotSpec:
        tbl = self.table(raw, where)
        self.keys(tbl, _ROBOT_KEYS, where)
        for k in ("name", "model", "start"):
            if k not in tbl:
                self.fail(f"{where}.{k}", "a value (required)", detail="missing")
        name = self.string(tbl["name"], f"{where}.name")
        try:
            check_chunk(name, "name")
        except ProtocolError:
            self.fail(f"{where}.name", "1-64 characters of [A-Za-z0-9_-.]", name)
        model_name = tbl["model"]
        if model_name not in MODELS:
            self.fail(f"{where}.model", _one_of(MODELS), model_name)
        model = MODELS[model_name]
        if "overrides" in tbl:
            ov = self.table(tbl["overrides"], f"{where}.overrides")
            try:
                model = with_overrides(model, ov)
            except ModelError as e:
                self.fail(f"{where}.overrides.{e.field}", e.expected, detail=str(e))
        start = self.vec2(tbl["start"], f"{where}.start")
        yaw = math.radians(self.number(tbl.get("yaw_deg", 0.0), f"{where}.yaw_deg"))
        if "goal" in tbl and "waypoints" in tbl:
            self.fail(f"{where}.goal", "either goal or waypoints, not both", detail="got both")
        if "goal" in tbl:
            waypoints = (Waypoint(p=self.vec2(tbl["goal"], f"{where}.goal")),)
            self.goal_shorthand.add(name)
        else:
            raw_wps = tbl.get("waypoints", [])
            if not isinstance(raw_wps, list):
                self.fail(
                    f"{where}.waypoints",
                    "an array of {p = [x, y], t = s, v = [vx, vy]}",
                    type(raw_wps).__name__,
                )
            waypoints = tuple(
                self.waypoint(w, f"{where}.waypoints[{j}]") for j, w in enumerate(raw_wps)
            )
        last_t = -math.inf
        for j, w in enumerate(waypoints):
            if w.t is None:
                continue
            if w.t <= last_t:
                self.fail(f"{where}.waypoints[{j}].t", f"a time > {last_t:g} s (increasing)", w.t)
            last_t = w.t
        tol = self.number(
            tbl.get("goal_tol_m", model.goal_tol_m), f"{where}.goal_tol_m", 0.0, strict=True
        )
        return RobotSpec(
            name=name,
            model=model,
            start_xy=start,
            start_yaw_rad=yaw,
            waypoints=waypoints,
            goal_tol_m=tol,
        )

    def waypoint(self, raw, where: str) -> Waypoint:
        tbl = self.table(raw, where)
        self.keys(tbl, _WAYPOINT_KEYS, where)
        if "p" not in tbl:
            self.fail(f"{where}.p", "a position [x, y] (m)", detail="missing")
        t = self.number(tbl["t"], f"{where}.t", 0.0) if "t" in tbl else None
        v = self.vec2(tbl["v"], f"{where}.v") if "v" in tbl else None
        return Waypoint(p=self.vec2(tbl["p"], f"{where}.p"), t=t, v=v)

    def check_robot_layout(self, robots, obstacles) -> None:
        """Unique names, no overlapping start discs, no start/waypoint in an inflated obstacle."""
        seen: dict[str, int] = {}
        for i, r in enumerate(robots):
            if r.name in seen:
                self.fail(
                    f"robots[{i}].name",
                    "a unique robot name",
                    detail=f"got {r.name!r} again (also robots[{seen[r.name]}])",
                )
            seen[r.name] = i
        for i, r in enumerate(robots):
            for j in range(i):
                q = robots[j]
                gap = (
                    float(np.hypot(*(r.start_xy - q.start_xy)))
                    - r.model.radius_m
                    - q.model.radius_m
                )
                if gap < 0:
                    self.fail(
                        f"robots[{i}].start",
                        f"a start clear of robots[{j}] ({q.name})",
                        detail=f"got discs overlapping by {-gap:.3f} m",
                    )
            for k, obs in enumerate(obstacles):
                dist = obstacle_distance(obs, r.start_xy)
                if dist < r.model.radius_m:
                    self.fail(
                        f"robots[{i}].start",
                        f"a start clear of obstacles[{k}] by the robot radius "
                        f"{r.model.radius_m:g} m",
                        detail=_too_close(r.start_xy, dist),
                    )
                for j, w in enumerate(r.waypoints):
                    dist = obstacle_distance(obs, w.p)
                    if dist < r.model.radius_m:
                        wp = "goal" if r.name in self.goal_shorthand else f"waypoints[{j}].p"
                        self.fail(
                            f"robots[{i}].{wp}",
                            f"a waypoint clear of obstacles[{k}] by the robot radius "
                            f"{r.model.radius_m:g} m",
                            detail=_too_close(w.p, dist),
                        )


def _too_close(p: np.ndarray, dist_m: float) -> str:
    where = "inside it" if dist_m < 0 else f"only {dist_m:.3f} m from it"
    return f"got [{p[0]:g}, {p[1]:g}] ({where})"
