"""Points of one LiDAR cluster -> obstacle shapes (paper §Recursive obstacle shape detection).

Two methods behind one interface (``detect_shape``/``detect_shapes(points, viewpoint_xy,
method)``):

- ``"paper"``: Algorithm 2. A circle through the first, middle and last points (the paper's
  three-point circle equation); if it degenerates (the paper's "D returns a zero" is its B = 0, a
  typo) or its radius is at least ``paper_radius_max_m`` (the paper's 100) the points are a face:
  a square on the first iteration; otherwise the test recurses into the first half (at most five
  iterations; the second half is tested too, or a corner near one end passes for a circle) and a
  straight sub-range means two faces meeting at a corner. Still curved at the end: the circle.
- ``"lsq"`` (the default, see bench-perception): least-squares fits of a line (a face), a convex
  corner (two lines, best split, from cumulative sums) and a circle (Kasa, refined by
  Gauss-Newton on the geometric distance), chosen by BIC (residual over a noise floor plus a
  complexity penalty). A line that fits to within the noise ends the search; a circle must bulge
  (sagitta) and have its centre beyond its points. Clusters no model explains are split at the
  point farthest from their chord (a concave corner, two objects the clustering joined).

Whatever the method, the shape must cover the true obstacle, because the planner trusts it:

- every cluster point ends up inside, and the fitted surface is covered by ``inflate_sigmas``
  times the point noise;
- a face is extended at each end up to where the next ray meets its line (the true edge lies in
  that gap), except at a split corner;
- a face seen from one side is extruded away from the robot by ``clip(face length, depth_min,
  depth_max)``: the paper's square (side = face length), capped so that a long wall does not
  become a slab over the space behind it;
- a corner is filled in (the rectangle two faces span; the triangle end-corner-end when it is
  not square) only when it bulges towards the robot, both faces are short
  (``corner_fill_max_m``) and both visibly end (``Ends``: the next ray saw nothing or something
  farther, off the face's line). Otherwise it may be two walls meeting: its faces are fitted
  one by one.

Points are world-frame ``(n x 2)`` in scan order; ``viewpoint_xy`` the sensor position (m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocol.geometry import Box, Circle, Obstacle, Triangle

METHODS = ("paper", "lsq")
# Picked by `drho-agent bench-perception`: the method that meets the coverage/excess/time targets.
DEFAULT_METHOD = "lsq"


class ShapeError(ValueError):
    """Bad input to shape detection (unknown method, malformed points)."""


@dataclass(frozen=True)
class ShapeParams:
    """Shape detection settings. Lengths in m, angles in rad."""

    noise_m: float = 0.01  # assumed point noise (1 sigma): the fit noise floor
    inflate_sigmas: float = 2.0  # a fitted surface is covered by inflate_sigmas * noise_m ...
    inflate_min_m: float = 0.005  # ... and every point by this margin
    depth_min_m: float = 0.2  # assumed depth behind a face seen from one side ...
    depth_max_m: float = 0.3  # ... = clip(face length, min, max)
    ray_step_rad: float = 2.0 * math.pi / 360.0  # used when the step cannot be read off the points
    extend_max_m: float = 0.5  # a face's end extension to the next ray, at most this
    extend_cos_min: float = 0.7  # the extension kept as map evidence: the gap at <= 45 deg
    right_angle_tol_rad: float = math.radians(10.0)  # corner within this of 90 deg: rectangle
    corner_fill_max_m: float = 1.5  # a corner is filled in only if both faces are this short
    triangle_min_angle_rad: float = math.radians(20.0)  # flatter triangles are not filled in
    single_point_radius_min_m: float = 0.02
    # paper
    paper_radius_max_m: float = 100.0  # the paper's threshold
    paper_max_iter: int = 5
    # lsq
    lsq_radius_max_m: float = 3.0  # a bigger circle is a face
    circle_min_sagitta_ratio: float = 0.15  # a circle seen from outside shows >= ~70 deg of arc
    corner_min_points: int = 3  # points per face of a corner
    gn_iterations: int = 3
    line_gate_sigmas: float = 1.5  # a line fitting to this RMS (x noise) ends the search: a face
    # detect_shapes: split clusters no single model explains
    split_rms_sigmas: float = 3.0
    split_min_points: int = 6
    split_max_depth: int = 3

    @property
    def inflate_m(self) -> float:
        return self.inflate_sigmas * self.noise_m + self.inflate_min_m


DEFAULT_PARAMS = ShapeParams()


@dataclass(frozen=True)
class Ends:
    """What the rays just outside a cluster saw: ``before_m`` is the range of the ray before the
    first point, ``after_m`` of the ray after the last (inf = no return), ``range_max_m`` the
    sensor range. Tells a face that really ends (an object edge) from one that only stops being
    seen (occluded, out of range, or split off at a grazing angle)."""

    before_m: float
    after_m: float
    range_max_m: float


def detect_shape(
    points: np.ndarray,
    viewpoint_xy: np.ndarray,
    method: str = DEFAULT_METHOD,
    params: ShapeParams = DEFAULT_PARAMS,
    ray_step_rad: float | None = None,
    ends: Ends | None = None,
) -> Obstacle | None:
    """One covering shape for a whole cluster, or None if it has no points.

    ``ray_step_rad``: the scan's angular step (rad); inferred from the points when omitted.
    ``ends``: the rays beside the cluster; None = the cluster is the whole object. A corner that
    :func:`detect_shapes` would split into two faces comes back as one face box here.
    """
    pts = _as_points(points)
    fit = _fit(pts, viewpoint_xy, method, params, ray_step_rad, ends)
    if fit is None:
        return None
    if fit.shape is not None:
        return fit.shape
    vp = np.asarray(viewpoint_xy, dtype=float).reshape(2)
    step = ray_step_rad if ray_step_rad is not None else _ray_step(pts, vp, params)
    return _shape_of(fit, pts, _View(vp, abs(step), ends, params))


def detect_shapes(
    points: np.ndarray,
    viewpoint_xy: np.ndarray,
    method: str = DEFAULT_METHOD,
    params: ShapeParams = DEFAULT_PARAMS,
    ray_step_rad: float | None = None,
    ends: Ends | None = None,
) -> list[tuple[Obstacle, np.ndarray]]:
    """Covering shapes for a cluster, split where one shape cannot explain it.

    Returns ``(shape, its points)`` pairs. Splits at a corner that is not filled in (a face
    longer than ``corner_fill_max_m``, or a face that does not visibly end), and, for ``lsq``,
    recursively at the point farthest from the chord when the best fit leaves an RMS residual
    above ``split_rms_sigmas`` times the noise (a concave corner, two objects the clustering did
    not separate). The paper's method otherwise takes each cluster whole.
    """
    pts = _as_points(points)
    vp = np.asarray(viewpoint_xy, dtype=float).reshape(2)
    step = ray_step_rad if ray_step_rad is not None else _ray_step(pts, vp, params)
    out: list[tuple[Obstacle, np.ndarray]] = []
    _detect_into(out, pts, vp, method, params, step, ends, 0)
    return out


def _detect_into(out, pts, vp, method, params, step, ends, depth) -> None:
    fit = _fit(pts, vp, method, params, step, ends)
    if fit is None:
        return
    n = len(pts)
    if fit.split_at is not None and depth <= params.split_max_depth:
        k = fit.split_at
        e0, e1 = _split_ends(ends)
        _detect_into(out, _trim_tail(pts[: k + 1], params), vp, method, params, step, e0, depth + 1)
        _detect_into(
            out, _trim_tail(pts[k:][::-1], params)[::-1], vp, method, params, step, e1, depth + 1
        )
        return
    floor = max(params.noise_m, 1e-3)
    if (
        method == "lsq"
        and depth < params.split_max_depth
        and n >= params.split_min_points
        and fit.rms > params.split_rms_sigmas * floor
    ):
        k = _split_index(pts)
        if 1 <= k <= n - 2:
            e0, e1 = _split_ends(ends)
            _detect_into(
                out, _trim_tail(pts[: k + 1], params), vp, method, params, step, e0, depth + 1
            )
            _detect_into(
                out,
                _trim_tail(pts[k:][::-1], params)[::-1],
                vp,
                method,
                params,
                step,
                e1,
                depth + 1,
            )
            return
    if fit.shape is None:  # a corner to split, but too deep in the recursion: one face box
        shape, support = _face_box(pts, _View(vp, abs(step), ends, params))
        out.append((shape, support))
        return
    out.append((fit.shape, pts if fit.support is None else fit.support))


SPLIT = math.nan  # an Ends value: the face meets the other face of a split corner here


def _split_ends(ends: Ends | None) -> tuple[Ends, Ends]:
    """Ends of the two parts of a split cluster: the outer ends as before, the inner ones
    marked SPLIT (no extension there: the other face takes over)."""
    if ends is None:
        ends = Ends(math.inf, math.inf, math.inf)  # the whole object: its ends are edges
    return (
        Ends(ends.before_m, SPLIT, ends.range_max_m),
        Ends(SPLIT, ends.after_m, ends.range_max_m),
    )


def _trim_tail(part: np.ndarray, params: ShapeParams) -> np.ndarray:
    """Drop points at the split end (the last rows) of a split-off face that lie off its line:
    the split point is only known to a ray or two, and a point of the other face would tilt
    and thicken this one."""
    if len(part) < 3:
        return part
    body = part[: max(len(part) - 3, 2)]
    m = body.mean(axis=0)
    u = _principal_dir(body - m)
    off = np.abs((part - m) @ np.array([-u[1], u[0]]))
    lim = 3.0 * max(params.noise_m, math.sqrt(float((off[: len(body)] ** 2).mean())))
    n = len(part)
    while n > 2 and off[n - 1] > lim:
        n -= 1
    return part[:n]


@dataclass
class _Fit:
    shape: Obstacle | None  # None: a corner to split (see split_at)
    rms: float  # RMS residual of the points to the fitted model (before covering), m
    model: str
    split_at: int | None = None  # two walls meeting at this point: fit them one by one
    support: np.ndarray | None = None  # points + the face ends extended to the next rays


@dataclass(frozen=True)
class _View:
    """Where a cluster was seen from and how: viewpoint (m), ray step (rad), ends, settings."""

    vp: np.ndarray
    step: float
    ends: Ends | None
    params: ShapeParams


def _fit(pts, viewpoint_xy, method, params, ray_step_rad, ends) -> _Fit | None:
    if method not in METHODS:
        raise ShapeError(f"method: expected one of {', '.join(METHODS)}; got {method!r}")
    if len(pts) == 0:
        return None
    vp = np.asarray(viewpoint_xy, dtype=float).reshape(2)
    step = ray_step_rad if ray_step_rad is not None else _ray_step(pts, vp, params)
    view = _View(vp, abs(step), ends, params)
    if len(pts) == 1:
        return _Fit(_single_point(pts[0], view), 0.0, "point")
    if method == "paper":
        return _paper(pts, view)
    return _lsq(pts, view)


def _as_points(points) -> np.ndarray:
    pts = np.asarray(points, dtype=float)
    if pts.size == 0:
        return pts.reshape(0, 2)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ShapeError(f"points: expected shape (n, 2), got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ShapeError("points: non-finite values")
    return pts


def _ray_step(pts: np.ndarray, vp: np.ndarray, params: ShapeParams) -> float:
    """Angular step between consecutive points as seen from the viewpoint (rad)."""
    if len(pts) < 2:
        return params.ray_step_rad
    d = pts - vp
    ang = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    step = abs(ang[-1] - ang[0]) / (len(pts) - 1)
    return step if step > 1e-6 else params.ray_step_rad


# -- the paper's Algorithm 2 --------------------------------------------------------------------


def circle_through(p1, p2, p3) -> tuple[np.ndarray, float, float]:
    """The paper's three-point circle: ``(centre, radius, B)``; radius inf when B = 0."""
    (x1, y1), (x2, y2), (x3, y3) = p1, p2, p3
    b = 2.0 * (x1 * (y2 - y3) + x2 * (y3 - y1) + x3 * (y1 - y2))
    if b == 0.0:
        return np.array([np.nan, np.nan]), math.inf, 0.0
    s1, s2, s3 = x1 * x1 + y1 * y1, x2 * x2 + y2 * y2, x3 * x3 + y3 * y3
    cx = (s1 * (y2 - y3) + s2 * (y3 - y1) + s3 * (y1 - y2)) / b
    # The paper's A^y terms carry (x_j - x_k); with its sign convention the centre's y needs the
    # opposite order (x_k - x_j), which is what is written here.
    cy = (s1 * (x3 - x2) + s2 * (x1 - x3) + s3 * (x2 - x1)) / b
    return np.array([cx, cy]), math.hypot(x1 - cx, y1 - cy), b


def _paper(pts, view: _View) -> _Fit:
    params = view.params
    n = len(pts)
    lo, hi = 0, n - 1
    straight = lambda b, radius: b == 0.0 or radius >= params.paper_radius_max_m  # noqa: E731
    for it in range(1, params.paper_max_iter + 1):
        if hi - lo < 2:
            break
        mid = (lo + hi) // 2
        _, radius, b = circle_through(pts[lo], pts[mid], pts[hi])
        if it > 1 and not straight(b, radius) and hi < n - 1:
            # The paper recurses into the first half; a corner in it leaves the second half
            # straight, so look there too, or a corner near one end passes for a circle.
            m2 = (hi + n - 1) // 2
            _, r2, b2 = circle_through(pts[hi], pts[m2], pts[n - 1])
            if n - 1 - hi >= 2 and straight(b2, r2):
                b, radius = b2, r2
        if straight(b, radius):
            if it == 1:  # the whole cluster is one face: the paper's square
                return _face_fit(pts, view, _line_rms(pts))
            # A straight sub-range after a curved whole: two faces meeting at a corner. The paper
            # takes the middle point as the corner; the point farthest from the chord is the same
            # for a symmetric view and right for any other.
            k = _split_index(pts)
            corner = _intersect_lines(pts[: k + 1], pts[k:]) if 2 <= k <= n - 3 else None
            return _corner_fit(pts, k, pts[k] if corner is None else corner, 0.0, view)
        hi = mid  # "the middle value between the two selected points is taken"
    centre, radius, b = circle_through(pts[0], pts[n // 2], pts[-1])
    if b == 0.0 or not np.isfinite(radius):
        return _face_fit(pts, view, _line_rms(pts))
    return _Fit(_cover_circle(centre, pts, params, radius), 0.0, "circle")


def _corner_fit(pts, k, corner, rms, view: _View) -> _Fit:
    """The filled-in corner if it qualifies; else its two faces, fitted one by one."""
    got = _corner_shape(pts, k, corner, view)
    if got is not None:
        return _Fit(got[0], rms, "corner", support=got[1])
    if 1 <= k <= len(pts) - 2:  # two faces, fitted one by one (the whole-face box on demand)
        return _Fit(None, _line_rms(pts), "face", k)
    return _face_fit(pts, view, _line_rms(pts))


def _face_fit(pts, view: _View, rms: float, split: int | None = None) -> _Fit:
    box, support = _face_box(pts, view)
    return _Fit(box, rms, "face", split, support)


def _shape_of(fit: _Fit, pts: np.ndarray, view: _View) -> Obstacle:
    """The fit's shape; for a corner left to be split, one face box over all its points."""
    return fit.shape if fit.shape is not None else _face_box(pts, view)[0]


# -- least squares --------------------------------------------------------------------------------


def _lsq(pts, view: _View) -> _Fit:
    params, vp = view.params, view.vp
    n = len(pts)
    s2 = max(params.noise_m, 1e-4) ** 2
    log_n = math.log(n)
    centre_of_mass = pts.sum(axis=0) / n
    q = pts - centre_of_mass
    line_rss = _tls_rss(q)
    if line_rss <= n * (params.line_gate_sigmas * params.noise_m) ** 2:
        # A line explains the points to within the noise: no curve or corner can show clearly.
        return _face_fit(pts, view, math.sqrt(line_rss / n))

    def bic(rss: float, k: int) -> float:  # residual over the noise floor + complexity
        return n * math.log(rss / n + s2) + k * log_n

    best = ("face", bic(line_rss, 2), line_rss)
    corner = None
    m = params.corner_min_points
    if n >= 2 * m - 1:
        corner = _corner_lsq(q, m)
        if corner is not None:
            k, c_local, rss = corner
            c = c_local + centre_of_mass
            if _is_convex_corner(pts[0], c, pts[-1], vp):
                if bic(rss, 5) < best[1]:
                    best = ("corner", bic(rss, 5), rss)
                corner = (k, c, rss)
            else:
                corner = None
    circ = None
    if n >= 4:
        circ = _circle_lsq(q, params.gn_iterations, best[1], bic)
        if circ is not None:
            c, r, rss = circ
            c = c + centre_of_mass
            # A convex obstacle seen from outside has its centre beyond its points; and a circle
            # must bulge clearly (sagitta over the chord), or a short noisy face passes for an
            # arc of a huge circle.
            half_chord = 0.5 * math.hypot(*(pts[-1] - pts[0]))
            sagitta = r - math.sqrt(max(r * r - half_chord * half_chord, 0.0))
            if (
                r <= params.lsq_radius_max_m
                and sagitta
                >= max(3.0 * params.noise_m, params.circle_min_sagitta_ratio * 2.0 * half_chord)
                and np.dot(c - vp, c - vp) > np.dot(centre_of_mass - vp, centre_of_mass - vp)
            ):
                if bic(rss, 3) < best[1]:
                    best = ("circle", bic(rss, 3), rss)
                circ = (c, r, rss)
            else:
                circ = None
    model, _, rss = best
    rms = math.sqrt(max(rss, 0.0) / n)
    if model == "circle":
        return _Fit(_cover_circle(circ[0], pts, params, circ[1]), rms, model)
    if model == "corner":
        return _corner_fit(pts, corner[0], corner[1], rms, view)
    return _face_fit(pts, view, rms)


def _tls_rss(q: np.ndarray) -> float:
    """Total-least-squares line residual (sum of squared orthogonal distances) of centred points."""
    sxx = float(q[:, 0] @ q[:, 0])
    syy = float(q[:, 1] @ q[:, 1])
    sxy = float(q[:, 0] @ q[:, 1])
    return max(0.5 * (sxx + syy) - math.hypot(0.5 * (sxx - syy), sxy), 0.0)


def _line_rms(pts: np.ndarray) -> float:
    return math.sqrt(_tls_rss(pts - pts.mean(axis=0)) / len(pts))


def _principal_dir(q: np.ndarray) -> np.ndarray:
    sxx = float(q[:, 0] @ q[:, 0])
    syy = float(q[:, 1] @ q[:, 1])
    sxy = float(q[:, 0] @ q[:, 1])
    th = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
    return np.array([math.cos(th), math.sin(th)])


def _circle_lsq(
    q: np.ndarray,
    iterations: int,
    to_beat: float = math.inf,
    bic=None,
) -> tuple[np.ndarray, float, float] | None:
    """Kasa algebraic circle fit of centred points (closed form), then Gauss-Newton on the
    geometric distance: Kasa shrinks the radius of short arcs, and a too-small circle would not
    cover the obstacle. Returns ``(centre, radius, rss)`` in the centred frame. The refinement
    is skipped (None) when even a much better fit would lose to score ``to_beat``."""
    x, y = q[:, 0], q[:, 1]
    n = len(q)
    sxx, syy, sxy = float(x @ x), float(y @ y), float(x @ y)
    z = x * x + y * y
    sxz, syz = float(x @ z), float(y @ z)
    det = sxx * syy - sxy * sxy
    if abs(det) < 1e-18:
        return None
    a = 0.5 * (syy * sxz - sxy * syz) / det
    b = 0.5 * (sxx * syz - sxy * sxz) / det
    r = math.sqrt(a * a + b * b + (sxx + syy) / n)
    if bic is not None and math.isfinite(to_beat):
        dx, dy = x - a, y - b
        res = np.sqrt(dx * dx + dy * dy) - r
        if bic(0.25 * float(res @ res), 3) >= to_beat:
            return None  # Gauss-Newton rarely gains 4x: not worth refining
    for _ in range(iterations):
        dx, dy = x - a, y - b
        dist = np.sqrt(dx * dx + dy * dy)
        if float(dist.min()) < 1e-9:
            return None
        ux, uy = dx / dist, dy / dist
        res = dist - r
        sux, suy = float(ux.sum()), float(uy.sum())
        jtj = np.array(
            [
                [float(ux @ ux), float(ux @ uy), sux],
                [float(ux @ uy), float(uy @ uy), suy],
                [sux, suy, float(n)],
            ]
        )
        jtr = np.array([float(ux @ res), float(uy @ res), float(res.sum())])
        try:
            step = np.linalg.solve(jtj, jtr)  # J = -[ux, uy, 1]: delta = (J'J)^-1 J' r
        except np.linalg.LinAlgError:
            break
        a, b, r = a + step[0], b + step[1], abs(r + step[2])
        if abs(step).max() < 1e-7:
            break
    dx, dy = x - a, y - b
    res = np.sqrt(dx * dx + dy * dy) - r
    rss = float(res @ res)
    if not (math.isfinite(rss) and math.isfinite(r)):
        return None
    return np.array([a, b]), r, rss


def _corner_lsq(q: np.ndarray, m: int) -> tuple[int, np.ndarray, float] | None:
    """Best split of an ordered point run into two TLS lines sharing point k.

    Every split is scored at once from cumulative sums of the second moments. Returns the split
    index, the corner (intersection of the two lines, centred frame) and the residual.
    """
    n = len(q)
    x, y = q[:, 0], q[:, 1]
    cols = np.column_stack((np.ones(n), x, y, x * x, x * y, y * y))
    cum = np.vstack((np.zeros((1, 6)), np.cumsum(cols, axis=0)))
    k = np.arange(m - 1, n - m + 1)  # both faces have >= m points
    if k.size == 0:
        return None
    left = cum[k + 1]
    right = cum[n] - cum[k]
    rl = _scatter_rss(left)
    rr = _scatter_rss(right)
    total = rl + rr
    i = int(np.argmin(total))
    kb = int(k[i])
    c = _intersect_lines(q[: kb + 1], q[kb:])
    if c is None:
        return None
    return kb, c, float(total[i])


def _scatter_rss(s: np.ndarray) -> np.ndarray:
    """TLS residuals from rows of sums ``[n, x, y, xx, xy, yy]``."""
    n = s[:, 0]
    mx, my = s[:, 1] / n, s[:, 2] / n
    cxx = s[:, 3] - n * mx * mx
    cxy = s[:, 4] - n * mx * my
    cyy = s[:, 5] - n * my * my
    return np.maximum(0.5 * (cxx + cyy) - np.hypot(0.5 * (cxx - cyy), cxy), 0.0)


def _intersect_lines(a: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """Intersection of the TLS lines through point sets ``a`` and ``b``; None if near parallel."""
    ma, mb = a.mean(axis=0), b.mean(axis=0)
    ua, ub = _principal_dir(a - ma), _principal_dir(b - mb)
    den = ua[0] * ub[1] - ua[1] * ub[0]
    if abs(den) < math.sin(math.radians(10.0)):
        return None
    d = mb - ma
    s = (d[0] * ub[1] - d[1] * ub[0]) / den
    return ma + s * ua


def _is_convex_corner(p_first, corner, p_last, vp) -> bool:
    """The corner bulges towards the viewpoint: it lies on the viewpoint's side of the chord."""
    chord = p_last - p_first
    side_c = chord[0] * (corner[1] - p_first[1]) - chord[1] * (corner[0] - p_first[0])
    side_v = chord[0] * (vp[1] - p_first[1]) - chord[1] * (vp[0] - p_first[0])
    return side_c * side_v > 0


def _split_index(pts: np.ndarray) -> int:
    """Index of the point farthest from the chord first -> last (Douglas-Peucker split)."""
    chord = pts[-1] - pts[0]
    norm = math.hypot(chord[0], chord[1])
    if norm < 1e-12:
        return len(pts) // 2
    d = np.abs(chord[0] * (pts[:, 1] - pts[0, 1]) - chord[1] * (pts[:, 0] - pts[0, 0])) / norm
    return int(np.argmax(d))


# -- covering shapes ------------------------------------------------------------------------------


def _unit(v: np.ndarray) -> np.ndarray:
    n = math.hypot(v[0], v[1])
    return v / n if n > 1e-12 else np.array([1.0, 0.0])


def _end_extension(p_end, outward, view: _View) -> tuple[float, float]:
    """How far a face may continue unseen past its end point ``p_end`` in the unit direction
    ``outward``: up to where the next ray meets the face's line (law of sines in the triangle
    viewpoint, end point, that meeting point), at most ``extend_max_m``. Returns that and the
    part of it kept as map evidence (capped at the gap seen at ``extend_cos_min``: a grazing
    view's wide gap is for the moment, later views see the edge better)."""
    rx, ry = float(p_end[0]) - float(view.vp[0]), float(p_end[1]) - float(view.vp[1])
    r = math.hypot(rx, ry)
    if r < 1e-9:
        return 0.0, 0.0
    cos_b = -(rx * float(outward[0]) + ry * float(outward[1])) / r  # angle at the end point
    beta = math.acos(max(-1.0, min(1.0, cos_b)))
    step = view.step
    cap = view.params.extend_max_m
    den = math.sin(beta + step)
    gap = cap if beta + step >= math.pi or den <= 1e-9 else min(r * math.sin(step) / den, cap)
    return gap, min(gap, r * math.tan(step) / view.params.extend_cos_min)


def _end_is_edge(p_end, outward, adj_range_m, view: _View) -> bool:
    """Does the face visibly end at ``p_end``? ``outward``: unit direction along the face away
    from the cluster; ``adj_range_m``: range of the ray just beyond (inf = no return; -inf =
    unknown, e.g. the other part of a split cluster).

    It ends if the ray beyond would have met the face's line within range but returned nothing
    or something farther that is not on that line. It does not if that ray was blocked by
    something nearer (occlusion), would meet the line beyond range, or hit the line itself (the
    same face, split off at a grazing angle).
    """
    if view.ends is None:
        return True
    if not adj_range_m > -math.inf:  # unknown, occluded or SPLIT (nan)
        return False
    ray = p_end - view.vp
    r_end = math.hypot(ray[0], ray[1])
    if adj_range_m < r_end:
        return False
    # The adjacent ray: rotate the end ray by one step, towards ``outward``.
    sign = 1.0 if (ray[0] * outward[1] - ray[1] * outward[0]) > 0 else -1.0
    th = math.atan2(ray[1], ray[0]) + sign * view.step
    d = np.array([math.cos(th), math.sin(th)])
    normal = np.array([-outward[1], outward[0]])
    den = float(normal @ d)
    if abs(den) < 1e-9:
        return False
    t_line = float(normal @ ray) / den  # range at which the adjacent ray meets the face line
    if not (0.0 < t_line < view.ends.range_max_m):
        return False
    if not math.isfinite(adj_range_m):
        return True
    tol = 3.0 * view.params.noise_m + r_end * math.tan(view.step) * 0.5
    return abs(adj_range_m - t_line) * abs(den) > tol


def _single_point(p, view: _View) -> Circle:
    """A lone return: something at most ~2 ray gaps wide; a disc just behind the hit point."""
    ray = p - view.vp
    r = math.hypot(ray[0], ray[1])
    core = max(r * math.tan(view.step), view.params.single_point_radius_min_m)
    centre = p + core * _unit(ray)
    return Circle(centre, core + view.params.inflate_m)


def _cover_circle(centre, pts, params, r_fit: float = 0.0) -> Circle:
    """The fitted circle grown to cover the fit by ``inflate_sigmas`` x noise and every point."""
    d = pts - centre
    r = max(
        float(np.sqrt((d * d).sum(axis=1)).max()), r_fit + params.inflate_sigmas * params.noise_m
    )
    return Circle(centre, r + params.inflate_min_m)


def _face_box(pts, view: _View) -> tuple[Box, np.ndarray]:
    """A face seen from one side, extruded away from the viewpoint (the paper's perpendiculars).
    Returns the box and its support: the points plus the face ends extended to the next rays
    (what the map keeps covering when it refits)."""
    params = view.params
    n = len(pts)
    m = pts.sum(axis=0) / n
    q = pts - m
    x, y = q[:, 0], q[:, 1]
    th = 0.5 * math.atan2(2.0 * float(x @ y), float(x @ x) - float(y @ y))
    ux, uy = math.cos(th), math.sin(th)
    mx, my = float(m[0]), float(m[1])
    if -uy * (mx - view.vp[0]) + ux * (my - view.vp[1]) < 0:
        ux, uy = -ux, -uy  # so that v = (-uy, ux) points away from the robot
    su = x * ux + y * uy
    sv = y * ux - x * uy
    i0, i1 = int(su.argmin()), int(su.argmax())
    u = np.array([ux, uy])
    (e0, k0), (e1, k1) = _end_extension(pts[i0], -u, view), _end_extension(pts[i1], u, view)
    if view.ends is not None:  # no extension past a split corner: the other face goes on
        for i, adj in ((0, view.ends.before_m), (n - 1, view.ends.after_m)):
            if math.isnan(adj) and i == i0:
                e0 = k0 = 0.0
            if math.isnan(adj) and i == i1:
                e1 = k1 = 0.0
    pad = params.inflate_min_m
    s0, s1 = float(su[i0]), float(su[i1])
    depth = min(max(s1 - s0, params.depth_min_m), params.depth_max_m)
    u_lo, u_hi = s0 - e0 - pad, s1 + e1 + pad
    # The face: in front of every point, and of the fitted line by inflate_sigmas x noise.
    v_lo = min(float(sv.min()), -params.inflate_sigmas * params.noise_m) - pad
    v_hi = max(float(sv.max()), depth) + pad  # the assumed depth behind the fitted face
    cu, cv = 0.5 * (u_lo + u_hi), 0.5 * (v_lo + v_hi)
    centre = (mx + cu * ux - cv * uy, my + cu * uy + cv * ux)
    box = Box.fast(centre, (0.5 * (u_hi - u_lo), 0.5 * (v_hi - v_lo)), math.atan2(uy, ux))
    ends = np.array(
        [[pts[i0, 0] - k0 * ux, pts[i0, 1] - k0 * uy], [pts[i1, 0] + k1 * ux, pts[i1, 1] + k1 * uy]]
    )
    return box, np.concatenate((pts, ends))


def _corner_shape(pts, k, corner, view: _View) -> tuple[Obstacle, np.ndarray] | None:
    """Two faces meeting at ``corner`` (points ``[:k+1]`` and ``[k:]``), filled in: the rectangle
    they span, or the triangle (end, corner, end) when the corner is not square. None (split
    into faces instead) unless both faces are short (``corner_fill_max_m``) and visibly end:
    a longer or cut-off face may be a wall, and filling it in would cover the space behind."""
    params = view.params
    if k < 1 or k > len(pts) - 2:
        return None
    d0 = pts[0] - corner
    d1 = pts[-1] - corner
    l0, l1 = math.hypot(*d0), math.hypot(*d1)
    if l0 < 1e-6 or l1 < 1e-6 or max(l0, l1) > params.corner_fill_max_m:
        return None
    u0, u1 = d0 / l0, d1 / l1
    if view.ends is not None and not (
        _end_is_edge(pts[0], u0, view.ends.before_m, view)
        and _end_is_edge(pts[-1], u1, view.ends.after_m, view)
    ):
        return None
    (g0, k0), (g1, k1) = _end_extension(pts[0], u0, view), _end_extension(pts[-1], u1, view)
    e_first, e_last = pts[0] + g0 * u0, pts[-1] + g1 * u1
    angle = math.acos(max(-1.0, min(1.0, float(u0 @ u1))))
    infl = params.inflate_min_m + params.noise_m  # beyond the extreme points of both faces
    cloud = np.vstack((pts, e_first, e_last, corner))
    support = np.vstack((pts, pts[0] + k0 * u0, pts[-1] + k1 * u1))
    if abs(angle - 0.5 * math.pi) <= params.right_angle_tol_rad:
        # The longer face sets the frame: its fitted direction, not its noisy end point.
        face = pts[: k + 1] if l0 >= l1 else pts[k:]
        u = _principal_dir(face - face.mean(axis=0)) if len(face) >= 3 else (u0 if l0 >= l1 else u1)
        v = np.array([-u[1], u[0]])
        su, sv = cloud @ u, cloud @ v
        lo_u, hi_u = su.min() - infl, su.max() + infl
        lo_v, hi_v = sv.min() - infl, sv.max() + infl
        centre = 0.5 * (lo_u + hi_u) * u + 0.5 * (lo_v + hi_v) * v
        box = Box.fast(centre, [0.5 * (hi_u - lo_u), 0.5 * (hi_v - lo_v)], math.atan2(u[1], u[0]))
        return box, support
    tri = np.array([e_first, corner, e_last])
    if _min_angle(tri) < params.triangle_min_angle_rad:
        return None  # a sliver: one face is too short or too oblique to bound the third side
    shape = _cover_triangle(tri, cloud, infl)
    return None if shape is None else (shape, support)


def _min_angle(tri: np.ndarray) -> float:
    """Smallest interior angle of a triangle (rad)."""
    out = math.pi
    for i in range(3):
        a, b = tri[i - 1] - tri[i], tri[(i + 1) % 3] - tri[i]
        na, nb = math.hypot(*a), math.hypot(*b)
        if na < 1e-9 or nb < 1e-9:
            return 0.0
        out = min(out, math.acos(max(-1.0, min(1.0, float(a @ b) / (na * nb)))))
    return out


def _cover_triangle(tri: np.ndarray, cloud: np.ndarray, infl: float) -> Triangle | None:
    """Push each edge of ``tri`` out until every cloud point is inside, plus ``infl``."""
    if abs(_cross(tri[1] - tri[0], tri[2] - tri[0])) < 1e-9:
        return None
    if _cross(tri[1] - tri[0], tri[2] - tri[0]) < 0:
        tri = tri[::-1]
    normals, offsets = [], []
    for i in range(3):
        a, b = tri[i], tri[(i + 1) % 3]
        e = b - a
        nrm = _unit(np.array([e[1], -e[0]]))  # outward for CCW
        normals.append(nrm)
        offsets.append(max(float(nrm @ a), float((cloud @ nrm).max())) + infl)
    verts = []
    for i in range(3):
        j = (i - 1) % 3  # vertex i is where edge i-1 meets edge i
        mat = np.array([normals[j], normals[i]])
        verts.append(np.linalg.solve(mat, [offsets[j], offsets[i]]))
    return Triangle(np.array(verts))


def _cross(a, b) -> float:
    return float(a[0] * b[1] - a[1] * b[0])
