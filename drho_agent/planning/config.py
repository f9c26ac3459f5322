"""Planner configuration: one robot's figures and the horizon, plus nested sections of tuning.

``PlannerConfig`` holds the robot's model figures (order, radius, limits, sensing range, goal
tolerance) and the horizon layout at its top level, and one frozen section per concern:
``safety``, ``cost``, ``neighbours``, ``roundabout``, ``arrival``, ``fallback``, ``solver`` and
``guide``. ``PlannerConfig.from_model`` fills the robot's figures from a model and applies the
per-model defaults; ``planner_config_for`` adds a ``--planner-config`` TOML file, whose top-level
keys are the top-level fields and whose tables are the sections::

    horizon_s = 4.0
    [neighbours]
    share = 0.6
    [guide]
    enabled = false

An unknown key or a value of the wrong type is rejected with the file, the key and what was
expected. Units: m, s, m/s, m/s^2, m/s^3, rad.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path

from drho_agent.planning.bspline import SplineSpec


class ConfigError(ValueError):
    """A planner configuration that cannot be used (names the file and key where there is one)."""


@dataclass(frozen=True)
class SafetyConfig:
    """How the safe regions and the dynamic limits enter the QP."""

    mode: str = "samples"  # "samples": regions at the samples (paper); "hull": whole segments
    hull_samples: int = 1  # hull mode: regions of this many samples per segment (0: all)
    hull_dyn: str = "samples"  # hull mode: limits at the samples, or "hull" (control points)
    regions: str = "corridor"  # static regions along the last plan ("corridor") or per sample
    limit_dirs: int = 4  # 2: per-axis box limits (paper); 4: octagon; 8: 16-gon
    dyn_stride: int = 2  # dynamic limits at every n-th sample
    map_margin_m: float = 0.05  # kept from map obstacles beyond the radius (perception error)
    max_obstacles: int = 16  # nearest map obstacles that shape one region
    map_slack_w: float = 10000.0  # > 0: map rows soft with this weight (heavier than neighbours)


@dataclass(frozen=True)
class CostConfig:
    """The QP's objective (paper: Q_{n-1}, Q_n, Q_final) and the soft obstacle term."""

    w_lower: float = 0.05  # Q_{n-1}: weight on the derivative below the order
    w_upper: float = 0.5  # Q_n: weight on the order's derivative
    w_final: float = 10.0  # pull of each goal point
    w_end_vel: float = 2.0  # pull toward the final waypoint's velocity
    w_obs: float = 1.0  # soft obstacle-distance term
    obs_kp: float = 10.0  # its steepness, 1/m
    obs_rho_m: float = 0.1  # its reach beyond the region, m


@dataclass(frozen=True)
class NeighbourConfig:
    """How predicted neighbours contract the safe regions (paper §Safe Region with other Robots)."""

    # A prediction extrapolated further is wrong in a crowd where everyone reacts; from_model
    # shortens it for fast 2nd-order robots.
    horizon_s: float = 2.0  # neighbour rows only this far ahead, s (<= 0: all, the paper)
    # Head-on pairs then both veer the same way.
    tilt_rad: float = 0.5  # every neighbour row turned clockwise by this, rad
    tilt_min_closing_mps: float = 0.1  # tilt only against neighbours closing faster, m/s
    margin_m: float = 0.1  # added to each neighbour's footprint for prediction error, m
    jerk_margin_factor: float = 1.0  # jerk-limited robots add this x |v| a_max / j_max (m)
    share: float = 0.5  # fraction of the free gap to a neighbour this robot may close, 0-1
    share_by_speed: bool = True  # split the gap by closing speed, else evenly
    slack_w: float = 1000.0  # > 0: neighbour rows soft (exact penalty) with this weight
    # The neighbour plans too, and keeps its share of the gap.
    hold_at_contact: bool = True  # hold each prediction where it would first touch this robot
    # A braking neighbour lags its extrapolated past, so rows cover where it would stop.
    brake_mps2: float = 2.5  # rows swept back to a stop at this rate (the fleet's hardest), m/s^2
    brake_window_s: float = 0.5  # ... over this first part of the horizon, s (0: off)
    # A state older than this grows the neighbour's footprint by 0.5 brake_mps2 (age - fresh)^2:
    # past one broadcast period, delay or loss hides how it changed speed since.
    fresh_s: float = 0.05  # a neighbour state this old counts as fresh, s
    # Such a plan cannot keep its share of the gap, and holding back meets every row.
    yield_intrusion_m: float = 0.05  # a plan this deep in its neighbour rows comes to rest, m
    yield_horizon_s: float = 1.0  # ... counted within this first part of the horizon, s


@dataclass(frozen=True)
class RoundaboutConfig:
    """A clockwise pull round the place a crowd would meet (``planning.roundabout``), so a crowd
    turns one way instead of deadlocking in the middle."""

    enabled: bool = True  # the pull on (from_model: off for diff-drive and jerk-limited)
    horizon_s: float = 3.0  # how far ahead constant-velocity runs are checked, s
    # Wide, so the whole crowd keeps the pull until each robot leaves the ring.
    clear_m: float = 2.0  # a neighbour counts if its run comes this close to this one's, m
    gap_m: float = 0.4  # ring sized to hold every counted robot this far apart, m
    min_conflicts: int = 2  # neighbours needed to form a ring
    lead_s: float = 1.0  # the pull's soft goal, this far ahead at top speed, s
    weight: float = 10.0  # the pull's cost weight
    min_dist_m: float = 1.0  # no pull this close to the waypoint, m


@dataclass(frozen=True)
class ArrivalConfig:
    """When the plan expects to reach its waypoints, and parking once it has."""

    # The goal repeated after the arrival makes staying part of the cost, so the estimate can be
    # tight without carrying the plan past the goal.
    eta_slack: float = 1.1  # arrival estimate = trapezoidal profile time x this
    stay_step_s: float = 0.5  # the goal again every this after the arrival, s (0: off)
    min_lead_s: float = 0.3  # timed waypoints nearer than this in time count as untimed, s
    # The QP's own answer there is that hold, so solving it costs CPU for nothing.
    park: bool = True  # at rest on the final goal, reuse the hold without a QP
    park_tol_m: float = 0.01  # ... when this close to the goal and to the last hold, m
    park_speed_mps: float = 0.01  # ... and slower than this, m/s
    park_clearance_m: float = 0.2  # ... and no neighbour predicted this close, m


@dataclass(frozen=True)
class FallbackConfig:
    """Reusing the previous plan when no QP solves, and the rows near the plan's start."""

    prev_margin_s: float = 1.0  # the previous plan must still cover now + this, s
    prev_tol_m: float = 0.15  # ... and pass this close to the current position, m
    prev_tol_mps: float = 0.3  # ... and velocity, m/s
    guard_s: float = 0.25  # region rows this close to now relax to what braking allows, s


@dataclass(frozen=True)
class SolverConfig:
    """The PIQP adapter's settings."""

    pad_to: int = 1  # inequality rows padded to a multiple of this (1: re-setup on change)
    precond_iter: int = 0  # PIQP's Ruiz equilibration passes per setup/update


@dataclass(frozen=True)
class GuideConfig:
    """A guide point round mapped obstacles for a robot that stalled (``planning.guide``)."""

    enabled: bool = True  # use the guide point when stalled
    after_s: float = 1.0  # standing still this long off the goal engages the guide, s
    progress_s: float = 2.0  # ... or coming no closer to the next waypoint this long, s
    max_age_s: float = 0.5  # a guide point stays in use this long after it was computed, s
    cell_m: float = 0.1  # grid resolution, m
    window_m: float = 4.0  # half side of the square grid window around the robot, m
    clearance_m: float = 0.1  # kept from obstacles beyond the robot's radius, m
    look_m: float = 3.0  # how far along the straight line a blockage counts, m
    left_cost: float = 0.05  # extra relative cost of cells left of the line: a fixed tie-break
    # A path hugging the margin round a corner is visible only a cell or two ahead.
    min_ahead_m: float = 1.0  # the guide point at least this far along the path, m
    standing_mps: float = 0.05  # neighbours slower than this for standing_s are obstacles, m/s
    standing_s: float = 1.0  # ... over this long, s


SECTIONS = {
    "safety": SafetyConfig,
    "cost": CostConfig,
    "neighbours": NeighbourConfig,
    "roundabout": RoundaboutConfig,
    "arrival": ArrivalConfig,
    "fallback": FallbackConfig,
    "solver": SolverConfig,
    "guide": GuideConfig,
}
# The model figures from_model reads (the LiDAR range becomes the sensing range).
MODEL_FIELDS = ("order", "radius_m", "v_max_mps", "a_max_mps2", "j_max_mps3", "goal_tol_m")


@dataclass(frozen=True)
class PlannerConfig:
    """One robot's planner parameters; ``from_model`` fills the robot's figures from its model."""

    order: int = 2  # derivative the robot commands: 2 acceleration, 3+ jerk-limited
    radius_m: float = 0.2  # footprint radius, m
    v_max_mps: float = 1.0  # speed limit, m/s
    a_max_mps2: float = 2.0  # acceleration limit, m/s^2
    j_max_mps3: float | None = None  # jerk limit, m/s^3 (orders >= 3 only)
    goal_tol_m: float = 0.1  # a waypoint is reached within this, m
    sensing_range_m: float = 3.5  # the LiDAR's range: half side of the region box, m
    horizon_s: float = 4.0  # planning horizon, a multiple of segment_s, s
    segment_s: float = 1.0  # B-spline knot span, s
    tau_s: float = 0.1  # spacing of the samples that carry regions and limits, s
    safety: SafetyConfig = field(default_factory=SafetyConfig)  # section
    cost: CostConfig = field(default_factory=CostConfig)  # section
    neighbours: NeighbourConfig = field(default_factory=NeighbourConfig)  # section
    roundabout: RoundaboutConfig = field(default_factory=RoundaboutConfig)  # section
    arrival: ArrivalConfig = field(default_factory=ArrivalConfig)  # section
    fallback: FallbackConfig = field(default_factory=FallbackConfig)  # section
    solver: SolverConfig = field(default_factory=SolverConfig)  # section
    guide: GuideConfig = field(default_factory=GuideConfig)  # section

    def __post_init__(self) -> None:
        if self.order < 1 or self.order > 7:
            raise ValueError(f"order: expected 1..7, got {self.order}")
        for name in ("radius_m", "v_max_mps", "a_max_mps2", "tau_s", "sensing_range_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected > 0, got {getattr(self, name)}")
        n_seg = self.horizon_s / self.segment_s
        if self.segment_s <= 0 or abs(n_seg - round(n_seg)) > 1e-9 or round(n_seg) < 1:
            raise ValueError("horizon_s must be a positive multiple of segment_s")
        s = self.safety
        if s.mode not in ("samples", "hull"):
            raise ValueError(f"safety.mode: expected 'samples' or 'hull', got {s.mode!r}")
        if s.regions not in ("corridor", "point"):
            raise ValueError(f"safety.regions: expected 'corridor' or 'point', got {s.regions!r}")
        if s.hull_dyn not in ("samples", "hull"):
            raise ValueError(f"safety.hull_dyn: expected 'samples' or 'hull', got {s.hull_dyn!r}")
        if s.limit_dirs not in (2, 4, 8):
            raise ValueError(f"safety.limit_dirs: expected 2, 4 or 8, got {s.limit_dirs}")
        if not 0.0 <= self.arrival.stay_step_s < math.inf:
            raise ValueError(f"arrival.stay_step_s: expected >= 0, got {self.arrival.stay_step_s}")
        r = self.roundabout
        for name in ("horizon_s", "lead_s"):
            if not 0.0 < getattr(r, name) < math.inf:
                raise ValueError(f"roundabout.{name}: expected > 0, got {getattr(r, name)}")
        for name in ("clear_m", "gap_m", "weight", "min_dist_m"):
            if not 0.0 <= getattr(r, name) < math.inf:
                raise ValueError(f"roundabout.{name}: expected >= 0, got {getattr(r, name)}")
        if r.min_conflicts < 1:
            raise ValueError(f"roundabout.min_conflicts: expected >= 1, got {r.min_conflicts}")
        if self.solver.pad_to < 1:
            raise ValueError(f"solver.pad_to: expected >= 1, got {self.solver.pad_to}")

    @classmethod
    def from_model(cls, model=None, overrides: dict | None = None) -> PlannerConfig:
        """From a ``protocol.models.ModelSpec`` (or anything with its field names), with the
        per-model defaults below, then ``overrides`` (nested like ``updated``'s)."""
        overrides = dict(overrides or {})
        top: dict = {}
        if model is not None:
            for name in MODEL_FIELDS:
                if hasattr(model, name):
                    top[name] = getattr(model, name)
            lidar = getattr(model, "lidar", None)
            if lidar is not None and hasattr(lidar, "range_max_m"):
                top["sensing_range_m"] = float(lidar.range_max_m)
        # The robot's figures as they will be, overrides included, pick the per-model defaults.
        fig = {**top, **{k: v for k, v in overrides.items() if k in MODEL_FIELDS}}
        sections: dict = {}
        if fig.get("order", cls.order) < 3:
            top["j_max_mps3"] = None
            # Neighbour rows over the time to cover 1.5 m at top speed, at least three of the
            # robot's own stops and at most the default: further out they held fast discs off
            # ways that cleared.
            v_top = fig.get("v_max_mps", cls.v_max_mps)
            a_top = fig.get("a_max_mps2", cls.a_max_mps2)
            sections["neighbours"] = {
                "horizon_s": min(NeighbourConfig.horizon_s, max(3.0 * v_top / a_top, 1.5 / v_top))
            }
            if getattr(model, "kind", None) == "diff":
                # A diff-drive robot meets a short pull by turning in place; it gained nothing.
                sections["roundabout"] = {"enabled": False}
        else:
            # Jerk-limited robots need continuous-time safety: a robot that cannot stop within
            # a sample spacing grazes what lies between samples.
            sections["safety"] = {"mode": "hull"}
            # Half the tilt: with the full tilt a crowd of them circled a junction as a vortex.
            sections["neighbours"] = {"tilt_rad": 0.25}
            # Their margins and tilt were fitted without the pull, and with it two touched.
            sections["roundabout"] = {"enabled": False}
        base = cls()
        return base.updated({**top, **sections}).updated(overrides)

    def updated(
        self, changes: dict | None = None, *, source: str = "planner config", **kw
    ) -> PlannerConfig:
        """A copy with ``changes`` applied: top-level fields by name, sections as dicts
        (``{"neighbours": {"share": 0.6}}``). Types are checked against the current values;
        an unknown name raises ``ConfigError`` naming ``source``."""
        changes = {**(changes or {}), **kw}
        top, nested = {}, {}
        for key, value in changes.items():
            if key in SECTIONS:
                if isinstance(value, SECTIONS[key]):
                    nested[key] = value
                    continue
                if not isinstance(value, dict):
                    raise ConfigError(
                        f"{source}: {key}: expected a table of "
                        f"{', '.join(_names(SECTIONS[key]))}, got {value!r}"
                    )
                section = getattr(self, key)
                nested[key] = _replace(section, value, f"{source}: {key}")
            elif key in _names(PlannerConfig):
                top[key] = _checked(
                    f"{source}: {key}", value, getattr(self, key), none_ok=key == "j_max_mps3"
                )
            else:
                raise ConfigError(
                    f"{source}: {key}: unknown planner parameter; expected one of "
                    f"{', '.join(_names(PlannerConfig))}"
                )
        try:
            return dataclasses.replace(self, **top, **nested)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{source}: {exc}") from None

    @property
    def spec(self) -> SplineSpec:
        return SplineSpec(
            self.order + 1, int(round(self.horizon_s / self.segment_s)), self.segment_s
        )

    @property
    def limits(self) -> tuple:
        """Limits of derivatives 1, 2, ...: velocity, acceleration, and jerk for n >= 3."""
        lims = (self.v_max_mps, self.a_max_mps2)
        return lims + ((self.j_max_mps3,) if self.order >= 3 else ())

    @property
    def n_init(self) -> int:
        """Orders fixed by the current state: up to n-1, and at most p, v, a (all we have)."""
        return min(self.order, 3)


def _names(cls) -> list[str]:
    return [f.name for f in fields(cls)]


def _replace(section, values: dict, where: str):
    known = _names(type(section))
    out = {}
    for key, value in values.items():
        if key not in known:
            raise ConfigError(
                f"{where}.{key}: unknown parameter; expected one of {', '.join(known)}"
            )
        out[key] = _checked(f"{where}.{key}", value, getattr(section, key))
    return dataclasses.replace(section, **out)


def _checked(where: str, value, current, none_ok: bool = False):
    """``value`` coerced to the type of ``current`` (int -> float allowed), or ConfigError."""
    if value is None and (none_ok or current is None):
        return None
    if isinstance(current, bool):
        ok = isinstance(value, bool)
    elif isinstance(current, float) or (current is None and none_ok):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif isinstance(current, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(current, str):
        ok = isinstance(value, str)
    else:
        ok = True
    if not ok:
        raise ConfigError(
            f"{where}: expected {type(current).__name__}, got {type(value).__name__} {value!r}"
        )
    return value


def load_overrides(path: str | None) -> dict:
    """The TOML table of a ``--planner-config`` file (empty without one)."""
    if path is None:
        return {}
    p = Path(path)
    try:
        with p.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def planner_config_for(robot, overrides_path: str | None = None) -> PlannerConfig:
    """A ``PlannerConfig`` for ``robot`` (a ``protocol.scenario.RobotSpec``): its model's
    figures, its own goal tolerance (a scenario may set one per robot), then the file's
    overrides."""
    base = PlannerConfig.from_model(robot.model, {"goal_tol_m": robot.goal_tol_m})
    return base.updated(load_overrides(overrides_path), source=str(overrides_path))
