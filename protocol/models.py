"""Robot models: the paper's hardware (TurtleBot3 Burger/Waffle, AscTec Firefly/Neo) and a disc.

A ``ModelSpec`` holds everything the world needs to simulate one robot (collision disc, limits,
LiDAR, tracking-controller gains) and what its agent needs to plan for it (planning order, limits,
the ``size`` numbers it broadcasts in ``fleet/state``). Pure data: no pymunk, no zenoh, so an agent
process can import it to learn its own model.

Figures the paper does not give, and where they come from:

- TurtleBot3 (ROBOTIS e-Manual): Burger 138 x 178 x 192 mm (l x w x h), 0.22 m/s, 2.84 rad/s,
  ~1 kg; Waffle 281 x 306 x 141 mm, 0.26 m/s, 1.82 rad/s, ~1.8 kg; LDS-01: 360 rays,
  0.12-3.5 m, 5 Hz. Collision disc = the circumscribed circle of the footprint (half diagonal).
  The acceleration limits (1.0 m/s^2, 3.2 rad/s^2) are what the TurtleBot3 navigation config
  allows; the e-Manual gives none.
- AscTec Firefly (hexacopter, ~1.6 kg with a LiDAR) and Neo (11" props, ~3 kg): collision radius
  incl. propellers 0.30 m / 0.40 m, heights 0.17 m / 0.24 m. Limits are chosen well inside what
  RotorS' models can do at a fixed altitude (tilt below ~15 deg): Firefly 1.5 m/s, 2.5 m/s^2,
  8 m/s^3; the heavier Neo 1.2 m/s, 2.0 m/s^2, 6 m/s^3. Attitude lag (first-order time constant of
  the achieved horizontal acceleration) 0.12 s / 0.18 s. LiDAR: the paper's Velodyne Puck cut to
  2D and 5 m; 360 rays at 10 Hz (coarser than the Puck's 0.2 deg, to keep the sim cheap).
- disc: the literature's circle-benchmark robot: holonomic, radius 0.2 m, 1.0 m/s, 2 m/s^2,
  360 rays, 5 m, 10 Hz.

Goal tolerance default: half the collision radius, at least 0.1 m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

KINDS = ("diff", "aerial", "holonomic")


@dataclass(frozen=True)
class LidarSpec:
    """A rotating 2D LiDAR at the body centre: ``n_rays`` per revolution, ``rate_hz`` revs/s."""

    n_rays: int
    range_min_m: float
    range_max_m: float
    rate_hz: float
    fov_rad: float = 2.0 * math.pi

    @property
    def ray_dt_s(self) -> float:
        """Time between consecutive rays, s."""
        return 1.0 / (self.rate_hz * self.n_rays)


@dataclass(frozen=True)
class Gains:
    """Tracking-controller gains; each kind uses its own subset.

    diff (Kanayama et al. 1990): ``kx`` 1/s on the along-track error, ``ky`` 1/m^2 on the
    cross-track error, ``kth`` 1/s on the heading error; a reference more than
    ``reverse_beyond_rad`` behind the heading is tracked driving backward (pi: never). aerial /
    holonomic: ``kp`` 1/s^2 on position error, ``kd`` 1/s on velocity error.
    """

    kx: float = 2.0
    ky: float = 12.0
    kth: float = 4.0
    reverse_beyond_rad: float = math.radians(100.0)
    kp: float = 6.0
    kd: float = 4.0


@dataclass(frozen=True)
class ModelSpec:
    """One robot model. Lengths m, speeds m/s, accelerations m/s^2, jerks m/s^3, angles rad.

    ``order``: the integrator order the agent plans for (2 ground/disc, 4 aerial).
    ``size``: the numbers broadcast in ``fleet/state`` (1 = sphere radius; 2 = cylinder radius and
    height; 3 = box l, w, h). ``j_max_mps3`` is None for 2nd-order models; ``yaw_rate_max_rps`` and
    ``yaw_acc_max_rps2`` only constrain diff-drive robots.
    """

    name: str
    kind: str
    order: int
    radius_m: float
    size: tuple[float, ...]
    v_max_mps: float
    a_max_mps2: float
    j_max_mps3: float | None
    yaw_rate_max_rps: float
    yaw_acc_max_rps2: float
    lidar: LidarSpec
    attitude_tau_s: float = 0.0
    mass_kg: float = 1.0
    gains: Gains = field(default_factory=Gains)

    @property
    def goal_tol_m(self) -> float:
        """Default goal tolerance: half the collision radius, at least 0.1 m."""
        return max(0.1, 0.5 * self.radius_m)


def _half_diagonal(l_m: float, w_m: float) -> float:
    return round(0.5 * math.hypot(l_m, w_m), 4)


LDS_01 = LidarSpec(n_rays=360, range_min_m=0.12, range_max_m=3.5, rate_hz=5.0)
PUCK_2D = LidarSpec(n_rays=360, range_min_m=0.1, range_max_m=5.0, rate_hz=10.0)

MODELS: dict[str, ModelSpec] = {
    m.name: m
    for m in (
        ModelSpec(
            name="burger",
            kind="diff",
            order=2,
            radius_m=_half_diagonal(0.138, 0.178),
            size=(0.138, 0.178, 0.192),
            v_max_mps=0.22,
            a_max_mps2=1.0,
            j_max_mps3=None,
            yaw_rate_max_rps=2.84,
            yaw_acc_max_rps2=3.2,
            lidar=LDS_01,
            mass_kg=1.0,
            gains=Gains(kx=2.0, ky=50.0, kth=3.0),
        ),
        ModelSpec(
            name="waffle",
            kind="diff",
            order=2,
            radius_m=_half_diagonal(0.281, 0.306),
            size=(0.281, 0.306, 0.141),
            v_max_mps=0.26,
            a_max_mps2=1.0,
            j_max_mps3=None,
            yaw_rate_max_rps=1.82,
            yaw_acc_max_rps2=3.2,
            lidar=LDS_01,
            mass_kg=1.8,
            gains=Gains(kx=2.0, ky=50.0, kth=3.0),
        ),
        ModelSpec(
            name="firefly",
            kind="aerial",
            order=4,
            radius_m=0.30,
            size=(0.30, 0.17),
            v_max_mps=1.5,
            a_max_mps2=2.5,
            j_max_mps3=8.0,
            yaw_rate_max_rps=math.inf,
            yaw_acc_max_rps2=math.inf,
            lidar=PUCK_2D,
            attitude_tau_s=0.12,
            mass_kg=1.6,
            gains=Gains(kp=6.0, kd=4.5),
        ),
        ModelSpec(
            name="neo",
            kind="aerial",
            order=4,
            radius_m=0.40,
            size=(0.40, 0.24),
            v_max_mps=1.2,
            a_max_mps2=2.0,
            j_max_mps3=6.0,
            yaw_rate_max_rps=math.inf,
            yaw_acc_max_rps2=math.inf,
            lidar=PUCK_2D,
            attitude_tau_s=0.18,
            mass_kg=3.0,
            gains=Gains(kp=4.0, kd=3.5),
        ),
        ModelSpec(
            name="disc",
            kind="holonomic",
            order=2,
            radius_m=0.20,
            size=(0.20,),
            v_max_mps=1.0,
            a_max_mps2=2.0,
            j_max_mps3=None,
            yaw_rate_max_rps=math.inf,
            yaw_acc_max_rps2=math.inf,
            lidar=LidarSpec(n_rays=360, range_min_m=0.05, range_max_m=5.0, rate_hz=10.0),
            mass_kg=1.0,
            gains=Gains(kp=8.0, kd=5.0),
        ),
    )
}

# Keys a scenario may override per robot (everything but identity and planning order).
OVERRIDABLE = tuple(
    f.name for f in fields(ModelSpec) if f.name not in ("name", "kind", "order", "lidar", "gains")
)
LIDAR_KEYS = tuple(f.name for f in fields(LidarSpec))
GAIN_KEYS = tuple(f.name for f in fields(Gains))


class ModelError(ValueError):
    """An unknown model or an invalid override; ``field`` names the offending key."""

    def __init__(self, message: str, field: str | None = None, expected: str = "") -> None:
        super().__init__(message)
        self.field = field
        self.expected = expected


def get_model(name: str) -> ModelSpec:
    """The built-in model ``name``; ``ModelError`` naming the choices if unknown."""
    try:
        return MODELS[name]
    except KeyError:
        raise ModelError(f"got {name!r}", "model", f"one of {', '.join(MODELS)}") from None


def with_overrides(model: ModelSpec, overrides: dict) -> ModelSpec:
    """A copy of ``model`` with ``overrides`` applied and checked.

    ``overrides`` maps ModelSpec field names to values; ``lidar`` and ``gains`` take dicts of
    their fields. Raises ``ModelError(field=...)`` for an unknown key, a wrong type, a
    non-positive size or limit.
    """
    top: dict = {}
    for key, value in overrides.items():
        if key == "lidar":
            top["lidar"] = _sub_override(model.lidar, value, "lidar", LIDAR_KEYS)
        elif key == "gains":
            top["gains"] = _sub_override(model.gains, value, "gains", GAIN_KEYS)
        elif key == "size":
            top["size"] = _size(value)
        elif key == "j_max_mps3":
            if model.order < 3:
                raise ModelError(
                    f"got {value!r}", key, f"no jerk limit ({model.name} is planned as 2nd order)"
                )
            top[key] = _positive(value, key)
        elif key in OVERRIDABLE:
            top[key] = _positive(value, key, allow_zero=key == "attitude_tau_s")
        else:
            raise ModelError(
                f"got unknown key {key!r}",
                key,
                f"one of {', '.join((*OVERRIDABLE, 'lidar', 'gains'))}",
            )
    out = replace(model, **top)
    if out.lidar.range_min_m >= out.lidar.range_max_m:
        raise ModelError(
            f"got {out.lidar.range_min_m:g} >= range_max_m {out.lidar.range_max_m:g}",
            "lidar.range_min_m",
            "range_min_m < range_max_m",
        )
    return out


def _sub_override(base, value, name: str, keys: tuple[str, ...]):
    if not isinstance(value, dict):
        raise ModelError(f"expected a table, got {type(value).__name__}", name, "a table")
    changes = {}
    for k, v in value.items():
        where = f"{name}.{k}"
        if k not in keys:
            raise ModelError(f"got unknown key {k!r}", where, f"one of {', '.join(keys)}")
        if k == "n_rays":
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 8192:
                raise ModelError(f"got {v!r}", where, "an integer in 1..8192")
            changes[k] = v
        elif k == "fov_rad":
            changes[k] = _positive(v, where)
            if changes[k] > 2 * math.pi + 1e-9:
                raise ModelError(f"got {v!r}", where, "a number in (0, 2 pi]")
        else:
            changes[k] = _positive(v, where, allow_zero=k in ("range_min_m",))
    return replace(base, **changes)


def _positive(value, where: str, allow_zero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ModelError(f"got {value!r}", where, "a finite number")
    if value < 0 or (value == 0 and not allow_zero):
        raise ModelError(f"got {value!r}", where, "a number >= 0" if allow_zero else "a number > 0")
    return float(value)


def _size(value) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)) or not 1 <= len(value) <= 3:
        raise ModelError(f"got {value!r}", "size", "a list of 1 to 3 numbers > 0")
    return tuple(_positive(v, "size") for v in value)
