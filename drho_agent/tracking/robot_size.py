"""A neighbour's broadcast size numbers -> the rotation-free footprint the planner avoids.

Paper §Accommodating the size: 1 number = sphere radius, 2 = cylinder radius and height, both a
circle in the plane; 3 = box ``l, w, h`` -> a square that stays valid whatever the robot's yaw.

The paper writes the square as ``P +- sqrt(2)*max(l)``. The smallest axis-aligned square that
contains an ``l x w`` box under every rotation has half-side equal to the box's half-diagonal
``sqrt(l^2 + w^2)/2`` (the box sweeps the disc of that radius, and that disc's bounding square is
the answer); the paper's figure over-states it by a factor of up to ~2.8, which would block narrow
passages for nothing. We use the half-diagonal.

The square is kept (rather than the tighter disc of the same radius) because it is the paper's
model; ``radius(size)`` is that disc radius, which is what perception needs to drop LiDAR points
that fall on a neighbour. All lengths in m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class RobotSizeError(ValueError):
    """Size numbers that do not describe a robot (count outside 1..3, non-finite)."""


@dataclass(frozen=True)
class Footprint:
    """A rotation-free footprint centred on the robot: ``circle`` (radius) or ``square`` (half
    side), ``half_m`` m either way."""

    kind: str
    half_m: float

    @property
    def radius_m(self) -> float:
        """Radius of the disc that contains the footprint."""
        return self.half_m * (np.sqrt(2.0) if self.kind == "square" else 1.0)

    def support_min(self, centres: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """``min_{x in footprint(c)} a . x`` for broadcastable centres and unit normals (.., 2)."""
        dot = np.sum(normals * centres, axis=-1)
        if self.kind == "square":
            return dot - self.half_m * (np.abs(normals[..., 0]) + np.abs(normals[..., 1]))
        return dot - self.half_m

    def closest_point(self, centres: np.ndarray, pts: np.ndarray) -> np.ndarray:
        """Point of the footprint nearest to each of ``pts`` (broadcast over ``..., 2``).

        For a point inside, the point itself.
        """
        d = pts - centres
        if self.kind == "square":
            return centres + np.clip(d, -self.half_m, self.half_m)
        n = np.linalg.norm(d, axis=-1, keepdims=True)
        scale = np.minimum(1.0, self.half_m / np.maximum(n, 1e-12))
        return centres + d * scale


def footprint(size) -> Footprint:
    """Footprint for 1-3 size numbers (see the module docstring)."""
    s = np.asarray(size, dtype=float).reshape(-1)
    if not 1 <= s.size <= 3 or not np.all(np.isfinite(s)):
        raise RobotSizeError(f"size: expected 1-3 finite numbers, got {s.tolist()}")
    s = np.abs(s)
    if s.size == 3:
        return Footprint("square", float(0.5 * np.hypot(s[0], s[1])))
    return Footprint("circle", float(s[0]))


def radius(size) -> float:
    """Radius of the disc the robot sweeps whatever its yaw, m (3 numbers: half the diagonal)."""
    return footprint(size).half_m
