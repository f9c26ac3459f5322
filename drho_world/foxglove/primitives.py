"""drho geometry as Foxglove scene primitives (pure: no I/O, no threads).

World frame: x right, y up, z out of the plane (m); yaw counter-clockwise from +x (rad). Every
function returns ``foxglove.messages`` objects; colours are RGBA in 0..1.
"""

from __future__ import annotations

import math

import numpy as np
from foxglove.messages import (
    Color,
    CubePrimitive,
    CylinderPrimitive,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    TriangleListPrimitive,
    Vector3,
)

from drho_world.recording.metrics import obstacle_outline

OBSTACLE_HEIGHT_M = 0.5
OBSTACLE_COLOUR = (0.45, 0.45, 0.5, 0.85)
# Tableau-like palette: robot i gets PALETTE[i % len(PALETTE)].
PALETTE = (
    (0.12, 0.47, 0.71),
    (1.00, 0.50, 0.05),
    (0.17, 0.63, 0.17),
    (0.84, 0.15, 0.16),
    (0.58, 0.40, 0.74),
    (0.55, 0.34, 0.29),
    (0.89, 0.47, 0.76),
    (0.50, 0.50, 0.50),
    (0.74, 0.74, 0.13),
    (0.09, 0.75, 0.81),
)


def timestamp(stamp_s: float) -> Timestamp:
    """A Foxglove timestamp from sim seconds (negative or non-finite clamps to 0)."""
    ns = to_ns(stamp_s)
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def to_ns(stamp_s: float) -> int:
    """Sim seconds as integer nanoseconds (negative or non-finite: 0)."""
    if not math.isfinite(stamp_s) or stamp_s <= 0.0:
        return 0
    return round(stamp_s * 1e9)


def colour(rgb: tuple, alpha: float = 1.0) -> Color:
    return Color(r=float(rgb[0]), g=float(rgb[1]), b=float(rgb[2]), a=float(alpha))


def robot_rgb(index: int) -> tuple:
    return PALETTE[index % len(PALETTE)]


def yaw_quaternion(yaw_rad: float) -> Quaternion:
    """The rotation by ``yaw_rad`` about +z."""
    h = 0.5 * float(yaw_rad)
    return Quaternion(x=0.0, y=0.0, z=math.sin(h), w=math.cos(h))


def pose(x_m: float, y_m: float, z_m: float = 0.0, yaw_rad: float = 0.0) -> Pose:
    return Pose(
        position=Vector3(x=float(x_m), y=float(y_m), z=float(z_m)),
        orientation=yaw_quaternion(yaw_rad),
    )


def points3(xy: np.ndarray, z_m: float = 0.0) -> list[Point3]:
    """Points (k, 2) in m as Foxglove points at height ``z_m``."""
    return [Point3(x=float(x), y=float(y), z=float(z_m)) for x, y in np.asarray(xy, float)]


def line(
    xy: np.ndarray,
    rgba: tuple,
    *,
    loop: bool = False,
    thickness_px: float = 2.0,
    z_m: float = 0.0,
) -> LinePrimitive:
    """A line strip (or closed loop) through points (k, 2), ``thickness_px`` screen pixels."""
    return LinePrimitive(
        type=LinePrimitiveLineType.LineLoop if loop else LinePrimitiveLineType.LineStrip,
        pose=pose(0.0, 0.0),
        thickness=float(thickness_px),
        scale_invariant=True,
        points=points3(xy, z_m),
        color=colour(rgba[:3], rgba[3] if len(rgba) > 3 else 1.0),
    )


def circle_points(c: np.ndarray, r_m: float, n: int = 32) -> np.ndarray:
    """``n`` points (n, 2) on the circle of centre ``c`` and radius ``r_m``."""
    a = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    return np.asarray(c, float) + r_m * np.column_stack([np.cos(a), np.sin(a)])


def is_convex(v: np.ndarray) -> bool:
    """Whether the polygon (k, 2) is convex (either orientation)."""
    d = np.roll(v, -1, axis=0) - v
    cross = d[:, 0] * np.roll(d, -1, axis=0)[:, 1] - d[:, 1] * np.roll(d, -1, axis=0)[:, 0]
    return bool(np.all(cross >= -1e-12) or np.all(cross <= 1e-12))


def fan(v: np.ndarray, rgba: tuple, z_m: float) -> TriangleListPrimitive:
    """A convex polygon (k, 2) filled as a triangle fan at height ``z_m``."""
    pts = []
    for i in range(1, len(v) - 1):
        pts.extend(points3(np.array([v[0], v[i], v[i + 1]]), z_m))
    return TriangleListPrimitive(pose=pose(0.0, 0.0), points=pts, color=colour(rgba[:3], rgba[3]))


def obstacle_primitives(ob) -> dict[str, list]:
    """One map obstacle as primitives by kind (``cylinders``, ``cubes``, ``triangles``,
    ``lines``), extruded to ``OBSTACLE_HEIGHT_M``; empty for an incomplete record."""
    out = obstacle_outline(ob)
    if out is None:
        return {}
    kind, data, r = out
    h = OBSTACLE_HEIGHT_M
    rgba = OBSTACLE_COLOUR
    if kind == "circle":
        return {
            "cylinders": [
                CylinderPrimitive(
                    pose=pose(data[0], data[1], 0.5 * h),
                    size=Vector3(x=2.0 * r, y=2.0 * r, z=h),
                    bottom_scale=1.0,
                    top_scale=1.0,
                    color=colour(rgba[:3], rgba[3]),
                )
            ]
        }
    if ob.kind == "box" and ob.half is not None:
        return {
            "cubes": [
                CubePrimitive(
                    pose=pose(ob.c[0], ob.c[1], 0.5 * h, float(ob.yaw or 0.0)),
                    size=Vector3(x=2.0 * float(ob.half[0]), y=2.0 * float(ob.half[1]), z=h),
                    color=colour(rgba[:3], rgba[3]),
                )
            ]
        }
    v = np.asarray(data, float)
    prims: dict[str, list] = {"lines": [line(v, (0.2, 0.2, 0.25, 1.0), loop=True, z_m=0.0)]}
    if is_convex(v):
        prims["triangles"] = [fan(v, rgba, h)]
        prims["lines"].append(line(v, (0.2, 0.2, 0.25, 1.0), loop=True, z_m=h))
    return prims


def footprint_primitives(
    size: tuple, x_m: float, y_m: float, yaw_rad: float, rgb: tuple, radius_m: float
) -> dict[str, list]:
    """A robot's body by its model's ``size`` numbers (1: sphere radius; 2: cylinder radius and
    height; 3: box length, width, height; m) at its pose, plus its collision circle of
    ``radius_m`` on the ground."""
    c = colour(rgb, 0.9)
    prims: dict[str, list] = {
        "lines": [line(circle_points((x_m, y_m), radius_m), rgb + (1.0,), loop=True, z_m=0.01)]
    }
    if len(size) == 3:
        l_m, w_m, h_m = size
        prims["cubes"] = [
            CubePrimitive(
                pose=pose(x_m, y_m, 0.5 * h_m, yaw_rad),
                size=Vector3(x=float(l_m), y=float(w_m), z=float(h_m)),
                color=c,
            )
        ]
    elif len(size) == 2:
        r_m, h_m = size
        prims["cylinders"] = [
            CylinderPrimitive(
                pose=pose(x_m, y_m, 0.5 * h_m, yaw_rad),
                size=Vector3(x=2.0 * r_m, y=2.0 * r_m, z=float(h_m)),
                bottom_scale=1.0,
                top_scale=1.0,
                color=c,
            )
        ]
    else:
        r_m = size[0] if size else radius_m
        prims["spheres"] = [
            SpherePrimitive(
                pose=pose(x_m, y_m, r_m, yaw_rad),
                size=Vector3(x=2.0 * r_m, y=2.0 * r_m, z=2.0 * r_m),
                color=c,
            )
        ]
    # Heading: a short segment from the centre along yaw.
    tip = np.array([x_m, y_m]) + max(radius_m, 0.1) * np.array(
        [math.cos(yaw_rad), math.sin(yaw_rad)]
    )
    prims["lines"].append(line(np.array([[x_m, y_m], tip]), (0.0, 0.0, 0.0, 1.0), z_m=0.02))
    return prims


def disc(c, r_m: float, rgba: tuple, z_m: float = 0.03, height_m: float = 0.01):
    """A flat disc of radius ``r_m`` around ``c`` (m) at height ``z_m``."""
    return CylinderPrimitive(
        pose=pose(float(c[0]), float(c[1]), z_m),
        size=Vector3(x=2.0 * r_m, y=2.0 * r_m, z=height_m),
        bottom_scale=1.0,
        top_scale=1.0,
        color=colour(rgba[:3], rgba[3] if len(rgba) > 3 else 1.0),
    )


def label(text: str, x_m: float, y_m: float, z_m: float) -> TextPrimitive:
    return TextPrimitive(
        pose=pose(x_m, y_m, z_m),
        billboard=True,
        font_size=14.0,
        scale_invariant=True,
        color=colour((0.05, 0.05, 0.05), 1.0),
        text=text,
    )
