"""2D LiDAR: ray casts against a pymunk space, and the timing of a rotating scanner.

Conventions (the ``protocol.Scan`` contract):

- A revolution of ``n`` rays starts at ``stamp``; ray ``i`` is measured at ``t_i = stamp + i*dt``
  with ``dt = 1/(rate_hz * n)``, so one revolution spans ``1/rate_hz`` s and the robot moves while
  it is taken (motion distortion, as on a real spinning LiDAR).
- In the sensor frame (= robot body frame, sensor at the body centre) ray ``i`` points at
  ``angle_min + i*angle_inc``; in the world frame at ``yaw(t_i) + angle_min + i*angle_inc`` from
  the position ``p(t_i)``.
- Ranges in m; "no return" is ``+inf``: nothing within ``range_max``, or a hit closer than
  ``range_min`` (a real scanner cannot measure those either and reports them as invalid).

The casts here are pure geometry (no timing): the world (``drho_world.sim.world``) decides which
rays are due at each physics step and from which pose.
"""

from __future__ import annotations

import math

import numpy as np
import pymunk

TWO_PI = 2.0 * math.pi

try:  # pymunk 7.x: the cffi module the public wrappers use
    from pymunk._chipmunk import ffi as _ffi
    from pymunk._chipmunk import lib as _lib

    _LOW_LEVEL = hasattr(_lib, "cpSpaceSegmentQueryFirst") and hasattr(pymunk.Space(), "_space")
except ImportError:  # pragma: no cover
    _LOW_LEVEL = False


def cast_rays(
    space: pymunk.Space,
    origins_xy: np.ndarray,
    angles_rad: np.ndarray,
    range_max_m: float,
    range_min_m: float = 0.0,
    shape_filter: pymunk.ShapeFilter | None = None,
) -> np.ndarray:
    """Ranges (n,) in m for rays from origins (n x 2) at world-frame angles (n,); +inf = no return.

    ``origins_xy`` may also be a single point (2,) shared by all rays. ``shape_filter`` selects
    the shapes a ray may hit (use a filter group to exclude the sensor's own body).
    """
    angles = np.atleast_1d(np.asarray(angles_rad, dtype=float))
    n = angles.size
    origins = np.asarray(origins_xy, dtype=float)
    if origins.ndim == 1:
        origins = np.broadcast_to(origins.reshape(1, 2), (n, 2))
    if origins.shape != (n, 2):
        raise ValueError(f"origins_xy: expected shape ({n}, 2), got {origins.shape}")
    if n == 0 or range_max_m <= 0.0:
        return np.full(n, np.inf)
    flt = shape_filter if shape_filter is not None else pymunk.ShapeFilter()
    seg = np.empty((n, 4))
    seg[:, :2] = origins
    seg[:, 2] = origins[:, 0] + range_max_m * np.cos(angles)
    seg[:, 3] = origins[:, 1] + range_max_m * np.sin(angles)
    out = cast_segments(space, seg, [(ray_filter(flt), n)])
    out *= range_max_m
    out[out < range_min_m] = np.inf
    return out


class _CFilter:
    """A ``ShapeFilter`` converted once to Chipmunk's struct (a ray query takes it by value)."""

    __slots__ = ("ptr", "value")

    def __init__(self, flt: pymunk.ShapeFilter) -> None:
        self.ptr = _ffi.new("cpShapeFilter *", (flt.group, flt.categories, flt.mask))
        self.value = self.ptr[0]  # a view into ``ptr``'s memory, kept alive with it


def ray_filter(shape_filter: pymunk.ShapeFilter):
    """``shape_filter`` in the form ``cast_segments`` takes (convert once, reuse per ray)."""
    return _CFilter(shape_filter) if _LOW_LEVEL else shape_filter


def cast_segments(space: pymunk.Space, seg: np.ndarray, filters: list) -> np.ndarray:
    """The first hit along each segment ``seg[i] = (x0, y0, x1, y1)`` (n x 4, m), as the
    fraction ``alpha`` of the segment's length (n,), +inf where nothing is hit.

    ``filters``: runs ``(ray_filter(...), count)`` covering the n segments in order (one run per
    sensor). Many robots' rays can go in one call: the per-call overhead is paid once, the
    per-ray cost is little more than Chipmunk's query itself.
    """
    seg = np.ascontiguousarray(seg, dtype=float)
    if seg.ndim != 2 or seg.shape[1] != 4:
        raise ValueError(f"seg: expected shape (n, 4), got {seg.shape}")
    n = len(seg)
    alphas = []
    hit = alphas.append
    inf = math.inf
    if _LOW_LEVEL:
        # pymunk has no batched query, and its wrapper builds a Shape and a SegmentQueryInfo per
        # hit: call Chipmunk through pymunk's own cffi handle, with the end points read straight
        # from the (x0, y0, x1, y1) rows as cpVect pairs.
        vec = _ffi.from_buffer("cpVect[]", seg)
        info = _ffi.new("cpSegmentQueryInfo *")
        cspace = space._space
        query = _lib.cpSpaceSegmentQueryFirst
        i = 0
        for flt, count in filters:
            f = flt.value
            for k in range(i, i + 2 * count, 2):
                hit(info.alpha if query(cspace, vec[k], vec[k + 1], 0.0, f, info) else inf)
            i += 2 * count
    else:  # pragma: no cover - a pymunk without the cffi module layout of 7.x
        rows = iter(seg.tolist())
        for flt, count in filters:
            for _, (xa, ya, xb, yb) in zip(range(count), rows, strict=False):
                q = space.segment_query_first((xa, ya), (xb, yb), 0.0, flt)
                hit(q.alpha if q is not None else inf)
    if len(alphas) != n:
        raise ValueError(f"filters: runs cover {len(alphas)} segments, expected {n}")
    return np.array(alphas, dtype=float)


def sensor_angles(n_rays: int, fov_rad: float = TWO_PI) -> tuple[float, float]:
    """``(angle_min, angle_inc)`` in rad for ``n_rays`` over ``fov_rad``, centred on the heading.

    A full circle has no duplicate ray at +pi (``angle_inc = 2 pi / n``); a partial field of view
    includes both edges.
    """
    if n_rays < 1:
        raise ValueError(f"n_rays: expected >= 1, got {n_rays}")
    if fov_rad >= TWO_PI - 1e-9:
        return -math.pi, TWO_PI / n_rays
    if n_rays == 1:
        return 0.0, 0.0
    return -0.5 * fov_rad, fov_rad / (n_rays - 1)


def ray_dt_s(n_rays: int, rate_hz: float) -> float:
    """Time between consecutive rays of a scanner doing ``rate_hz`` revolutions per second."""
    return 1.0 / (rate_hz * n_rays)
