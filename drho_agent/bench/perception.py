"""Perception benchmark: the local map built from simulated scans, held against ground truth.

A robot drives a scripted, smoothed path through a scene at its top speed. Scans are cast with the
world's own LiDAR code (``drho_world.sim.lidar.cast_rays`` on
``drho_world.sim.physics.static_space``) ray by ray from the true pose at each ray's time, so
they carry the motion distortion of a spinning scanner; range noise is Gaussian. Perception
sees only the scans and an odometry history sampled at 50 Hz from the true trajectory (plus
optional noise), as the agent does.

Metrics (over the final map plus every shape evicted on the way; areas on a 2 cm grid):

- ``coverage``: the fraction of the area of the *seen* true obstacles (boundary hit by >= 1 ray)
  that lies inside mapped shapes: safety; the planner trusts the map.
- ``excess``: mapped area outside every true obstacle over the seen true area: conservativeness.
- ``false_obstacles``: mapped shapes that touch no true obstacle; ``missed_obstacles``: seen true
  obstacles no mapped shape touches.
- ``scan_ms``: CPU time of ``perception.update_map`` per scan (thread time: on a shared machine
  wall time also counts other processes' load), p50 and p95.
- ``map_size``: obstacles in the map at the end.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from drho_agent.perception.local_map import LocalMap
from drho_agent.perception.pose_history import PoseHistory
from drho_agent.perception.scan import PerceptionParams, update_map
from drho_agent.perception.shapes import DEFAULT_METHOD, METHODS
from protocol import Obstacle, Scan
from protocol.geometry import Circle, from_message, signed_distance_many

GRID_M = 0.02
ODOM_HZ = 50.0


@dataclass(frozen=True)
class Sensor:
    """A robot and its LiDAR: speed (m/s), rays, range (m), revolution rate (Hz)."""

    name: str
    speed_mps: float
    n_rays: int
    range_max_m: float
    rate_hz: float
    range_min_m: float = 0.05


SENSORS = {
    "disc": Sensor("disc", 1.0, 360, 5.0, 10.0),
    "burger": Sensor("burger", 0.22, 360, 3.5, 5.0, 0.12),  # TurtleBot3 LDS-01
}


@dataclass(frozen=True)
class Scene:
    name: str
    description: str
    obstacles: tuple[Obstacle, ...]
    path: np.ndarray  # polyline waypoints (k x 2), m; smoothed before driving


def _box(cx, cy, hx, hy, yaw=0.0) -> Obstacle:
    return Obstacle(
        "box", c=np.array([cx, cy], float), half=np.array([hx, hy], float), yaw=float(yaw)
    )


def _circle(cx, cy, r) -> Obstacle:
    return Obstacle("circle", c=np.array([cx, cy], float), r=float(r))


def _tri(*pts) -> Obstacle:
    return Obstacle("polygon", pts=np.array(pts, float))


def _intersection() -> Scene:
    """The paper's intersection: two 3 m corridors crossing, bounded by 0.3 m walls."""
    obs = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            obs.append(_box(sx * 4.25, sy * 1.65, 2.75, 0.15))  # along x
            obs.append(_box(sx * 1.65, sy * 4.25, 0.15, 2.75))  # along y
    # Each arm is driven up one side, looped at its end and back down the other side.
    w = 0.6
    path = [
        (-6.5, -w),
        (-w, -w),  # west arm to the centre
        (-w, 6.0),
        (0.0, 6.6),
        (w, 6.0),
        (w, w),  # north arm loop
        (6.0, w),
        (6.6, 0.0),
        (6.0, -w),
        (w, -w),  # east arm loop
        (w, -6.0),
        (0.0, -6.6),
        (-w, -6.0),
        (-w, w),  # south arm loop
        (-6.5, w),
    ]
    return Scene(
        "intersection",
        "the paper's intersection: a cross of 3 m corridors",
        tuple(obs),
        np.array(path, float),
    )


def _field() -> Scene:
    """An unstructured field: boxes and circles of mixed sizes, driven in a lawn-mower path."""
    obs = (
        _box(-4.0, 2.6, 0.5, 0.3, 0.3),
        _circle(-1.2, 2.4, 0.35),
        _box(1.8, 2.8, 0.4, 0.4, -0.5),
        _circle(4.5, 2.4, 0.5),
        _circle(-4.5, -0.2, 0.25),
        _box(-1.8, 0.0, 0.6, 0.25, 1.2),
        _circle(1.0, 0.2, 0.6),
        _box(4.0, -0.3, 0.3, 0.5, 0.0),
        _box(-3.6, -2.8, 0.35, 0.35, 0.8),
        _circle(-0.5, -2.6, 0.3),
        _box(2.6, -2.6, 0.7, 0.3, -0.2),
    )
    path = [
        (-6.5, 4.1),
        (6.3, 4.1),
        (6.3, 1.2),
        (-6.3, 1.2),
        (-6.3, -1.4),
        (6.3, -1.4),
        (6.3, -4.2),
        (-6.5, -4.2),
    ]
    return Scene("field", "unstructured field: 11 boxes and circles", obs, np.array(path, float))


def _clutter() -> Scene:
    """A cluttered room-sized area: circles, boxes and triangles close together."""
    obs = (
        _tri((-4.2, 1.8), (-3.2, 1.6), (-3.8, 2.7)),
        _circle(-1.6, 2.2, 0.3),
        _box(0.4, 2.3, 0.45, 0.2, 0.4),
        _tri((2.0, 1.7), (3.0, 2.0), (2.3, 2.8)),
        _circle(4.3, 2.1, 0.4),
        _box(-4.0, -0.1, 0.3, 0.3, 0.2),
        _tri((-2.3, -0.6), (-1.4, -0.3), (-2.1, 0.5)),
        _circle(0.0, 0.0, 0.25),
        _box(1.7, -0.1, 0.5, 0.2, -0.7),
        _tri((3.5, -0.6), (4.6, -0.4), (3.9, 0.5)),
        _circle(-3.4, -2.4, 0.45),
        _box(-1.0, -2.3, 0.25, 0.5, 0.1),
        _tri((0.9, -2.9), (2.0, -2.7), (1.2, -1.8)),
        _circle(3.6, -2.3, 0.3),
    )
    path = [
        (-6.0, 3.9),
        (6.0, 3.9),
        (6.0, 1.05),
        (-6.0, 1.05),
        (-6.0, -1.3),
        (6.0, -1.3),
        (6.0, -4.0),
        (-6.0, -4.0),
    ]
    return Scene(
        "clutter", "cluttered: 14 circles, boxes and triangles", obs, np.array(path, float)
    )


SCENES = {s.name: s for s in (_intersection(), _field(), _clutter())}


# -- the scripted drive ---------------------------------------------------------------------------


class Drive:
    """Constant-speed motion along a smoothed polyline; heading along the path."""

    def __init__(self, waypoints: np.ndarray, speed_mps: float, step_m: float = 0.01) -> None:
        pts = np.asarray(waypoints, float)
        for _ in range(5):  # Chaikin corner cutting: bounded curvature, no heading jumps
            q = 0.75 * pts[:-1] + 0.25 * pts[1:]
            r = 0.25 * pts[:-1] + 0.75 * pts[1:]
            mid = np.empty((2 * len(q), 2))
            mid[0::2], mid[1::2] = q, r
            pts = np.vstack((pts[:1], mid, pts[-1:]))
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        s = np.concatenate(([0.0], np.cumsum(seg)))
        self.length_m = float(s[-1])
        fine = np.arange(0.0, self.length_m, step_m)
        xy = np.column_stack((np.interp(fine, s, pts[:, 0]), np.interp(fine, s, pts[:, 1])))
        # Corner cutting leaves a polyline: a heading that jumps at every vertex, which no
        # robot does. A 0.3 m moving average makes heading and turn rate continuous.
        k = max(int(round(0.3 / step_m)) | 1, 3)
        kernel = np.ones(k) / k
        padded = np.vstack((np.repeat(xy[:1], k // 2, 0), xy, np.repeat(xy[-1:], k // 2, 0)))
        xy = np.column_stack([np.convolve(padded[:, j], kernel, mode="valid") for j in (0, 1)])
        self._s = fine
        self._xy = xy
        d = np.gradient(self._xy, axis=0)
        self._yaw = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        self.speed_mps = float(speed_mps)
        self.duration_s = self.length_m / self.speed_mps

    def at(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = np.clip(np.asarray(t_s, float) * self.speed_mps, 0.0, self._s[-1])
        xy = np.column_stack(
            (np.interp(s, self._s, self._xy[:, 0]), np.interp(s, self._s, self._xy[:, 1]))
        )
        return xy, np.interp(s, self._s, self._yaw)


@dataclass
class Recording:
    """The scans of one drive and the odometry the agent would have had."""

    scans: list[Scan]
    odom_t: np.ndarray
    odom_xy: np.ndarray
    odom_yaw: np.ndarray
    seen: np.ndarray  # (n_obstacles,) bool: boundary hit by at least one ray
    robot_xy: np.ndarray  # robot position at the end of each scan (what eviction uses)


def record(
    scene: Scene,
    sensor: Sensor,
    noise_m: float,
    odom_noise_m: float = 0.0,
    seed: int = 0,
    max_scans: int | None = None,
) -> Recording:
    """Drive the scene and cast every scan with the world's LiDAR code."""
    from drho_world.sim.lidar import cast_rays, ray_dt_s, sensor_angles
    from drho_world.sim.physics import static_space

    rng = np.random.default_rng(seed)
    drive = Drive(scene.path, sensor.speed_mps)
    space = static_space(scene.obstacles)
    truth = [from_message(o) for o in scene.obstacles]
    angle_min, angle_inc = sensor_angles(sensor.n_rays)
    dt = ray_dt_s(sensor.n_rays, sensor.rate_hz)
    period = 1.0 / sensor.rate_hz
    n_scans = int(drive.duration_s / period)
    if max_scans is not None:
        n_scans = min(n_scans, max_scans)
    i = np.arange(sensor.n_rays)
    scans, ends = [], []
    seen = np.zeros(len(truth), dtype=bool)
    for k in range(n_scans):
        stamp = 1.0 + k * period  # sim time starts at 1 s, like a world that has run a while
        xy, yaw = drive.at(stamp - 1.0 + i * dt)
        ang = yaw + angle_min + i * angle_inc
        r = cast_rays(space, xy, ang, sensor.range_max_m, sensor.range_min_m)
        hit = np.isfinite(r)
        if hit.any():
            p = xy[hit] + r[hit, None] * np.column_stack((np.cos(ang[hit]), np.sin(ang[hit])))
            for j, sh in enumerate(truth):
                if not seen[j] and np.abs(signed_distance_many(sh, p)).min() < 1e-3:
                    seen[j] = True
        if noise_m > 0:
            r = np.where(hit, r + rng.normal(0.0, noise_m, r.size), r)
            r = np.where(r >= sensor.range_max_m, np.inf, r)
        scans.append(
            Scan(
                stamp=stamp,
                dt=dt,
                angle_min=angle_min,
                angle_inc=angle_inc,
                range_min=sensor.range_min_m,
                range_max=sensor.range_max_m,
                ranges=r.astype(np.float32),
            )
        )
        ends.append(drive.at(np.array([stamp - 1.0 + period]))[0][0])
    odom_t = np.arange(0.0, n_scans * period + 0.2, 1.0 / ODOM_HZ)
    oxy, oyaw = drive.at(odom_t)
    if odom_noise_m > 0:
        oxy = oxy + rng.normal(0.0, odom_noise_m, oxy.shape)
        oyaw = oyaw + rng.normal(0.0, odom_noise_m, oyaw.shape)  # ~1 cm at 1 m lever arm
    return Recording(scans, odom_t + 1.0, oxy, oyaw, seen, np.array(ends).reshape(-1, 2))


# -- a run ------------------------------------------------------------------------------------


@dataclass
class Row:
    scene: str
    method: str
    noise_m: float
    compensation: bool
    coverage: float
    excess: float
    false_obstacles: int
    missed_obstacles: int
    scan_ms: dict
    map_size: int
    extra: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {
            "scene": self.scene,
            "method": self.method,
            "noise_m": self.noise_m,
            "compensation": self.compensation,
            "coverage": round(self.coverage, 4),
            "excess": round(self.excess, 4),
            "false_obstacles": self.false_obstacles,
            "missed_obstacles": self.missed_obstacles,
            "scan_ms": {k: round(v, 3) for k, v in self.scan_ms.items()},
            "map_size": self.map_size,
        }


def run_map(
    rec: Recording, method: str, params: PerceptionParams, local_map: LocalMap | None = None
) -> tuple[LocalMap, list, list[float]]:
    """Feed a recording through perception; returns the map, every shape it ever held that was
    evicted, and the per-scan times (ms)."""
    lm = local_map or LocalMap()
    poses = PoseHistory()
    evicted: list = []
    times: list[float] = []
    j = 0
    period = rec.scans[1].stamp - rec.scans[0].stamp if len(rec.scans) > 1 else 0.1
    for k, scan in enumerate(rec.scans):
        # Odometry up to the end of the revolution: the scan is published when it completes.
        t_end = scan.stamp + period
        while j < len(rec.odom_t) and rec.odom_t[j] <= t_end:
            poses.add(rec.odom_t[j], rec.odom_xy[j], rec.odom_yaw[j])
            j += 1
        # CPU time of this thread: what the step costs, not what other processes on a shared
        # machine happened to take from it meanwhile (on an idle machine the two agree).
        t0 = time.thread_time()
        update_map(lm, scan, poses, (), rec.robot_xy[k], params, method=method)
        times.append((time.thread_time() - t0) * 1e3)
        evicted.extend(lm.last_evicted)
    return lm, evicted, times


def score(scene: Scene, seen: np.ndarray, mapped: Sequence, grid_m: float = GRID_M) -> dict:
    """Coverage, excess, false and missed obstacles on a raster (module doc)."""
    truth = [from_message(o) for o in scene.obstacles]
    boxes = [_bbox(s) for s in truth]
    lo = np.min([b[0] for b in boxes], axis=0) - 3.0
    hi = np.max([b[1] for b in boxes], axis=0) + 3.0
    shape_hw = np.ceil((hi - lo) / grid_m).astype(int)
    truth_all = np.zeros(shape_hw[::-1], dtype=bool)
    truth_seen = np.zeros_like(truth_all)
    truth_masks = []
    for s, was_seen in zip(truth, seen, strict=True):
        win = _raster(s, lo, grid_m, shape_hw)
        truth_masks.append(win)
        if win is None:
            continue
        (r0, r1, c0, c1), m = win
        truth_all[r0:r1, c0:c1] |= m
        if was_seen:
            truth_seen[r0:r1, c0:c1] |= m
    mapped_mask = np.zeros_like(truth_all)
    false_obs = 0
    for s in mapped:
        win = _raster(s, lo, grid_m, shape_hw)
        if win is None:
            continue
        (r0, r1, c0, c1), m = win
        mapped_mask[r0:r1, c0:c1] |= m
        if not np.any(m & truth_all[r0:r1, c0:c1]):
            false_obs += 1
    missed = 0
    for win, was_seen in zip(truth_masks, seen, strict=True):
        if not was_seen or win is None:
            continue
        (r0, r1, c0, c1), m = win
        if not np.any(m & mapped_mask[r0:r1, c0:c1]):
            missed += 1
    seen_area = int(truth_seen.sum())
    cov = float((truth_seen & mapped_mask).sum() / seen_area) if seen_area else 1.0
    exc = float((mapped_mask & ~truth_all).sum() / seen_area) if seen_area else 0.0
    return {
        "coverage": cov,
        "excess": exc,
        "false_obstacles": false_obs,
        "missed_obstacles": missed,
        "seen": int(seen.sum()),
        "total": len(truth),
    }


def _bbox(s) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(s, Circle):
        return s.centre - s.radius, s.centre + s.radius
    v = s.vertices
    return v.min(axis=0), v.max(axis=0)


def _raster(s, lo, grid_m, shape_hw):
    """The shape's cells: ``((r0, r1, c0, c1), mask)`` on the grid, or None if off the grid."""
    blo, bhi = _bbox(s)
    c0, r0 = np.maximum(np.floor((blo - lo) / grid_m).astype(int), 0)
    c1, r1 = np.minimum(np.ceil((bhi - lo) / grid_m).astype(int) + 1, shape_hw)
    if c1 <= c0 or r1 <= r0:
        return None
    xs = lo[0] + (np.arange(c0, c1) + 0.5) * grid_m
    ys = lo[1] + (np.arange(r0, r1) + 0.5) * grid_m
    gx, gy = np.meshgrid(xs, ys)
    sd = signed_distance_many(s, np.column_stack((gx.ravel(), gy.ravel())))
    return (r0, r1, c0, c1), (sd <= 0.0).reshape(gy.shape)


def run_bench(
    scenes: Sequence[str] = tuple(SCENES),
    methods: Sequence[str] = METHODS,
    noises: Sequence[float] = (0.0, 0.01),
    sensor: str = "disc",
    compensation_mode: str = "ray",
    odom_noise_m: float = 0.0,
    seed: int = 0,
    max_scans: int | None = None,
    params: PerceptionParams | None = None,
) -> list[Row]:
    """Rows for every scene x noise x method x compensation (on = ``compensation_mode``, off)."""
    sens = SENSORS[sensor]
    base = params or PerceptionParams()
    rows: list[Row] = []
    for name in scenes:
        scene = SCENES[name]
        for noise in noises:
            rec = record(scene, sens, noise, odom_noise_m, seed, max_scans)
            shape_prm = replace(base.shape, noise_m=max(noise, base.shape.noise_m))
            for method in methods:
                for comp in (True, False):
                    prm = replace(
                        base, compensation=compensation_mode if comp else "none", shape=shape_prm
                    )
                    lm, evicted, times = run_map(rec, method, prm)
                    sc = score(scene, rec.seen, lm.obstacles() + evicted)
                    rows.append(
                        Row(
                            scene=name,
                            method=method,
                            noise_m=float(noise),
                            compensation=comp,
                            coverage=sc["coverage"],
                            excess=sc["excess"],
                            false_obstacles=sc["false_obstacles"],
                            missed_obstacles=sc["missed_obstacles"],
                            scan_ms={
                                "p50": float(np.percentile(times, 50)),
                                "p95": float(np.percentile(times, 95)),
                            },
                            map_size=len(lm),
                            extra={
                                "seen": sc["seen"],
                                "total": sc["total"],
                                "scans": len(rec.scans),
                                **lm.counters(),
                            },
                        )
                    )
    return rows


def targets_met(rows: Sequence[Row], method: str = DEFAULT_METHOD) -> dict:
    """The issue's targets for ``method`` with compensation on at sigma = 1 cm."""
    mine = [
        r for r in rows if r.method == method and r.compensation and abs(r.noise_m - 0.01) < 1e-9
    ]
    return {
        "coverage>=0.99": all(r.coverage >= 0.99 for r in mine) if mine else None,
        "excess<=1.0": all(r.excess <= 1.0 for r in mine) if mine else None,
        "p95<=2ms": all(r.scan_ms["p95"] <= 2.0 for r in mine) if mine else None,
    }


def bench_json(rows: Sequence[Row], **settings) -> dict:
    """``{"bench": "perception", "machine", "commit", **settings, "default_method", "targets",
    "rows": [...]}``: ``settings`` are the ones ``run_bench`` ran with (robot, noise seed, ...),
    ``targets`` is ``targets_met(rows)``."""
    from protocol.provenance import provenance

    return {
        "bench": "perception",
        **provenance(),
        **settings,
        "default_method": DEFAULT_METHOD,
        "targets": targets_met(rows),
        "rows": [r.as_dict() for r in rows],
    }


def format_table(rows: Sequence[Row]) -> str:
    head = (
        f"{'scene':13s} {'method':6s} {'noise':>6s} {'comp':>4s} {'coverage':>8s} "
        f"{'excess':>7s} {'false':>5s} {'missed':>6s} {'p50 ms':>7s} {'p95 ms':>7s} "
        f"{'map':>4s} {'seen':>5s}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r.scene:13s} {r.method:6s} {r.noise_m:6.3f} {'on' if r.compensation else 'off':>4s} "
            f"{r.coverage:8.4f} {r.excess:7.3f} {r.false_obstacles:5d} {r.missed_obstacles:6d} "
            f"{r.scan_ms['p50']:7.3f} {r.scan_ms['p95']:7.3f} {r.map_size:4d} "
            f"{r.extra.get('seen', 0):>2d}/{r.extra.get('total', 0):<2d}"
        )
    return "\n".join(lines)


def _fmt_targets(t: dict) -> str:
    return ", ".join(f"{k}: {'yes' if v else ('n/a' if v is None else 'NO')}" for k, v in t.items())


def summary(rows: Sequence[Row]) -> str:
    return (
        f"default method {DEFAULT_METHOD}; targets (sigma 1 cm, compensation on): "
        f"{_fmt_targets(targets_met(rows))}"
    )
