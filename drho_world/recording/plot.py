"""The paper's figure types drawn from a recorded run (matplotlib, Agg, imported lazily).

- ``paths``: every robot's path in the plane with the obstacles; starts as circles (the robot's
  disc), goals as triangles, one colour per robot.
- ``xyt``: x-y against time in 3D.
- ``velocity``: v_x and v_y over time (truth).
- ``regions``: one plan cycle of one robot, from its ``Regions`` (``robot/<name>/regions``, one
  per cycle) and the plan of the same stamp: the safe polygon of every sample time
  (edges coloured by source: obstacle black, neighbour red, sensing range grey), the first
  sample's polygon without the neighbour rows dashed (so the contraction by neighbours shows), the
  planned trajectory, and the robots at that time.

``load_run`` reads what the figures need in one pass; ``draw(run, kind, out)`` writes one PNG.
Figures are built on ``matplotlib.figure.Figure`` directly (no pyplot state), so this is safe in
any process.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drho_world.recording.mcap_io import RecordingError, RunFile
from drho_world.recording.metrics import obstacle_outline
from protocol.errors import ProtocolError

KINDS = ("paths", "xyt", "velocity", "regions", "modes")
# Planner modes (Diag ``mode``) and their colours in the modes figure.
MODE_COLOURS = {
    "free": "tab:green",
    "guided": "tab:blue",
    "roundabout": "tab:purple",
    "yielding": "tab:orange",
    "holding": "0.55",
    "fallback": "tab:red",
}
SRC_OBSTACLE, SRC_NEIGHBOUR, SRC_RANGE, SRC_WINDOW = 0, 1, 2, -1
REGION_WINDOW_M = 25.0  # half-width of the clip window of a regions figure (bounds open sets)
_EDGE_STYLE = {
    SRC_OBSTACLE: {"color": "black", "lw": 1.2},
    SRC_NEIGHBOUR: {"color": "red", "lw": 1.6},
    SRC_RANGE: {"color": "0.6", "lw": 0.8},
    SRC_WINDOW: {"color": "0.8", "lw": 0.5, "ls": ":"},
}


class PlotError(RecordingError):
    """A figure cannot be drawn (matplotlib missing, no data for it, unknown robot)."""


def require_matplotlib():
    # Figures are saved through Agg by matplotlib.figure.Figure itself: no global backend switch,
    # so a host process that uses pyplot interactively is not disturbed.
    try:
        from matplotlib.figure import Figure
    except ImportError:
        raise PlotError("plotting needs matplotlib: pip install 'drho[plot]'") from None
    return Figure


# ---------------------------------------------------------------------------------------------
# Data


@dataclass
class RunData:
    """What the figures need from a recording.

    ``t`` (T,) sim s; ``p``, ``v``, ``goal`` (T, n, 2) aligned to ``names`` (NaN where a robot is
    absent from a sample). ``regions``/``traj``: the chosen cycle of ``robot`` (its ``Regions``
    and the plan of that stamp; regions only).
    """

    scenario: str | None = None
    obstacles: tuple = ()
    radius: dict = field(default_factory=dict)
    start: dict = field(default_factory=dict)
    names: list = field(default_factory=list)
    t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    p: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 2)))
    v: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 2)))
    goal: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 2)))
    robot: str | None = None
    regions: object | None = None
    traj: object | None = None
    modes: dict = field(default_factory=dict)  # robot -> (stamps (k,) s, modes list)

    @property
    def diag(self):
        """The chosen cycle's ``Regions`` (the name from when Diag carried them)."""
        return self.regions


def _neighbour_rows(d) -> int:
    return int(np.count_nonzero(np.asarray(d.region_src) == SRC_NEIGHBOUR))


def _has_obstacle_rows(d) -> bool:
    return bool(np.any(np.asarray(d.region_src) == SRC_OBSTACLE))


def load_run(
    path: str | Path,
    *,
    regions: bool = False,
    robot: str | None = None,
    at_s: float | None = None,
    modes: bool = False,
) -> RunData:
    """Read map and truth (and, with ``regions``, one cycle's regions) from a recording.

    The cycle is ``robot``'s ``Regions`` nearest to ``at_s``; without ``at_s``, the cycle with the
    most neighbour rows (the most contraction) among those whose regions have obstacle rows (at
    the start, before the first scans reach the regions, every robot is near and nothing else
    bounds them); without ``robot``, the first robot that has regions. Its plan is the
    trajectory of the same stamp (the nearest, if that one is missing). ``modes``: every
    robot's planner mode per cycle too.
    """
    run = RunFile(path)

    def wanted(key: str) -> bool:
        if key in ("world/map", "world/truth"):
            return True
        parts = key.split("/")
        if modes and len(parts) == 3 and parts[0] == "robot" and parts[2] == "diag":
            return True
        if not regions:
            return False
        return (
            len(parts) == 3
            and parts[0] == "robot"
            and parts[2] in ("regions", "traj")
            and (robot is None or parts[1] == robot)
        )

    data = RunData(robot=robot)
    samples = []
    best: dict[str, tuple[tuple, object]] = {}  # robot -> (score, regions); lower is better
    trajs: dict[str, list] = {}
    map_seen = False
    for m in run.messages(wanted):
        try:
            msg = m.decode()
        except ProtocolError:
            continue
        if m.key == "world/map":
            if not map_seen:
                map_seen = True
                data.scenario = msg.scenario
                data.obstacles = tuple(msg.obstacles)
                for info in msg.robots:
                    data.radius[info.name] = info.radius
                    data.start[info.name] = np.asarray(info.start, float)
                    if info.name not in data.names:
                        data.names.append(info.name)
        elif m.key == "world/truth":
            if len(msg.names) == len(msg.p) == len(msg.v) == len(msg.goal):
                samples.append(msg)
                for n in msg.names:
                    if n not in data.names:
                        data.names.append(n)
        else:
            name, leaf = m.key.split("/")[1:]
            if leaf == "traj":
                trajs.setdefault(name, []).append(msg)
                continue
            if leaf == "diag":
                stamps, seq = data.modes.setdefault(name, ([], []))
                stamps.append(msg.stamp)
                seq.append(msg.mode)
                continue
            if not regions or (robot is not None and name != robot):
                continue
            if len(msg.region_counts):
                score = (
                    (abs(msg.stamp - at_s), 0)
                    if at_s is not None
                    else (0 if _has_obstacle_rows(msg) else 1, -_neighbour_rows(msg))
                )
                if name not in best or score < best[name][0]:
                    best[name] = (score, msg)

    _align_truth(data, samples)
    if regions:
        order = [robot] if robot else [*data.names, *sorted(best)]
        for name in order:
            if name in best:
                data.robot = name
                data.regions = best[name][1]
                break
        if data.regions is not None and trajs.get(data.robot):
            cand = trajs[data.robot]
            data.traj = min(cand, key=lambda tr: abs(tr.stamp - data.regions.stamp))
    return data


def _align_truth(data: RunData, samples: list) -> None:
    samples.sort(key=lambda s: s.stamp)
    n, tn = len(data.names), len(samples)
    index = {nm: i for i, nm in enumerate(data.names)}
    data.t = np.array([s.stamp for s in samples])
    data.p = np.full((tn, n, 2), np.nan)
    data.v = np.full((tn, n, 2), np.nan)
    data.goal = np.full((tn, n, 2), np.nan)
    for k, s in enumerate(samples):
        cols = [index[nm] for nm in s.names]
        data.p[k, cols] = s.p
        data.v[k, cols] = s.v
        data.goal[k, cols] = s.goal


# ---------------------------------------------------------------------------------------------
# Geometry


def clip_halfplanes(
    a: np.ndarray, b: np.ndarray, src: np.ndarray, window: tuple
) -> tuple[np.ndarray, np.ndarray]:
    """The convex polygon ``{x : a_i . x <= b_i} ∩ window`` and each edge's source.

    ``a`` (k, 2), ``b`` (k,), ``src`` (k,); ``window`` = (xmin, xmax, ymin, ymax) in m. Returns
    vertices (m, 2) counter-clockwise and ``edge_src`` (m,): the source of the edge that ends at
    each vertex (``SRC_WINDOW`` for the window's own edges). Empty arrays if the set is empty.
    """
    x0, x1, y0, y1 = window
    poly = [np.array([x0, y0]), np.array([x1, y0]), np.array([x1, y1]), np.array([x0, y1])]
    lab = [SRC_WINDOW] * 4
    for ai, bi, si in zip(np.asarray(a, float), np.asarray(b, float), np.asarray(src), strict=True):
        if not poly:
            break
        nrm = float(np.hypot(*ai))
        if nrm < 1e-12:
            if bi < 0:
                poly, lab = [], []
            continue
        out, out_lab = [], []
        m = len(poly)
        for i in range(m):
            prev, cur = poly[i - 1], poly[i]
            dp, dc = ai @ prev - bi, ai @ cur - bi
            pin, cin = dp <= 1e-12 * nrm, dc <= 1e-12 * nrm
            if pin and cin:
                out.append(cur)
                out_lab.append(lab[i])
            elif pin and not cin:
                out.append(prev + (cur - prev) * (dp / (dp - dc)))
                out_lab.append(lab[i])
            elif cin and not pin:
                out.append(prev + (cur - prev) * (dp / (dp - dc)))
                out_lab.append(int(si))  # along the clipping line
                out.append(cur)
                out_lab.append(lab[i])
        poly, lab = out, out_lab
    if len(poly) < 3:
        return np.zeros((0, 2)), np.zeros(0, int)
    return np.array(poly), np.array(lab, int)


def region_rows(regions, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows (a (r, 2), b (r,), src (r,)) of region ``k`` of a ``Regions`` message."""
    counts = np.asarray(regions.region_counts, int)
    start = int(counts[:k].sum())
    stop = start + int(counts[k])
    ab = np.asarray(regions.region_ab, float)[start:stop]
    src = np.asarray(regions.region_src, int)[start:stop]
    if src.size != ab.shape[0]:
        src = np.full(ab.shape[0], SRC_OBSTACLE)
    return ab[:, :2], ab[:, 2], src


# ---------------------------------------------------------------------------------------------
# Drawing


def _colours(n: int):
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


def _draw_obstacles(ax, obstacles) -> None:
    from matplotlib.patches import Circle, Polygon

    for ob in obstacles:
        shape = obstacle_outline(ob)
        if shape is None:
            continue
        kind, geom, r = shape
        patch = Circle(geom, r) if kind == "circle" else Polygon(geom, closed=True)
        patch.set(facecolor="0.75", edgecolor="0.35", lw=0.8, zorder=1)
        ax.add_patch(patch)


def _final_goal(data: RunData, j: int) -> np.ndarray | None:
    g = data.goal[:, j]
    ok = ~np.isnan(g[:, 0])
    return g[ok][-1] if ok.any() else None


def _start(data: RunData, j: int) -> np.ndarray | None:
    name = data.names[j]
    if name in data.start:
        return data.start[name]
    p = data.p[:, j]
    ok = ~np.isnan(p[:, 0])
    return p[ok][0] if ok.any() else None


def _title(data: RunData, what: str) -> str:
    return f"{data.scenario or 'run'}: {what}"


def draw_paths(data: RunData, out: Path) -> None:
    from matplotlib.patches import Circle

    Figure = require_matplotlib()
    _need_truth(data, "paths")
    fig = Figure(figsize=(7, 7), dpi=110)
    ax = fig.add_subplot()
    _draw_obstacles(ax, data.obstacles)
    for j, (name, c) in enumerate(zip(data.names, _colours(len(data.names)), strict=True)):
        ax.plot(data.p[:, j, 0], data.p[:, j, 1], color=c, lw=1.4, label=name, zorder=3)
        s = _start(data, j)
        if s is not None:
            ax.add_patch(
                Circle(
                    s, data.radius.get(name, 0.1), facecolor="none", edgecolor=c, lw=1.4, zorder=4
                )
            )
        g = _final_goal(data, j)
        if g is not None:
            ax.plot(
                *g, marker="^", ms=9, color=c, markeredgecolor="black", mew=0.6, ls="none", zorder=5
            )
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(_title(data, "paths (o start, ^ goal)"))
    ax.grid(True, lw=0.3)
    if len(data.names) <= 16:
        ax.legend(fontsize=7, loc="best")
    fig.savefig(out)


def draw_xyt(data: RunData, out: Path) -> None:
    Figure = require_matplotlib()
    _need_truth(data, "xyt")
    fig = Figure(figsize=(8, 7), dpi=110)
    ax = fig.add_subplot(projection="3d")
    for j, (name, c) in enumerate(zip(data.names, _colours(len(data.names)), strict=True)):
        ax.plot(data.p[:, j, 0], data.p[:, j, 1], data.t, color=c, lw=1.2, label=name)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("t [s]")
    ax.set_title(_title(data, "x-y over time"))
    if len(data.names) <= 16:
        ax.legend(fontsize=7, loc="upper left")
    fig.savefig(out)


def draw_velocity(data: RunData, out: Path) -> None:
    Figure = require_matplotlib()
    _need_truth(data, "velocity")
    fig = Figure(figsize=(9, 6), dpi=110)
    axes = fig.subplots(2, 1, sharex=True)
    for j, (name, c) in enumerate(zip(data.names, _colours(len(data.names)), strict=True)):
        for ax, axis in zip(axes, (0, 1), strict=True):
            ax.plot(data.t, data.v[:, j, axis], color=c, lw=1.0, label=name)
    axes[0].set_ylabel("v_x [m/s]")
    axes[1].set_ylabel("v_y [m/s]")
    axes[1].set_xlabel("t [s]")
    axes[0].set_title(_title(data, "velocity per axis"))
    for ax in axes:
        ax.grid(True, lw=0.3)
    if len(data.names) <= 16:
        axes[0].legend(fontsize=7, loc="upper right", ncol=2)
    fig.savefig(out)


def draw_regions(data: RunData, out: Path) -> None:
    """One cycle's safe regions (see the module docstring)."""
    from matplotlib import colormaps
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle, Polygon

    from protocol.trajectory import evaluate

    Figure = require_matplotlib()
    d = data.regions
    if d is None:
        who = f"robot {data.robot!r}" if data.robot else "any robot"
        raise PlotError(f"regions: no regions recorded for {who}")
    k_n = len(d.region_counts)
    t_k = np.asarray(d.region_t, float)
    centres = None
    if data.traj is not None and len(t_k) == k_n:
        centres = evaluate(data.traj, t_k)
    # Clip in a wide window around the robot and its plan; then view what was drawn.
    j = data.names.index(data.robot) if data.robot in data.names else None
    here = _position_at(data, j, d.stamp) if j is not None else None
    pts = [c for c in (here,) if c is not None]
    if centres is not None:
        pts.extend(centres)
    centre = np.mean(pts, axis=0) if pts else np.zeros(2)
    window = (
        centre[0] - REGION_WINDOW_M,
        centre[0] + REGION_WINDOW_M,
        centre[1] - REGION_WINDOW_M,
        centre[1] + REGION_WINDOW_M,
    )
    regions = []
    for k in range(k_n):
        a, b, src = region_rows(d, k)
        poly, lab = clip_halfplanes(a, b, src, window)
        if len(poly):
            regions.append((k, a, b, src, poly, lab))

    fig = Figure(figsize=(8, 8), dpi=110)
    ax = fig.add_subplot()
    _draw_obstacles(ax, data.obstacles)
    cmap = colormaps["viridis"]
    segments: dict[tuple[int, bool], list] = {}
    for k, a, b, src, poly, lab in regions:
        first = k == regions[0][0]
        if first:
            ax.add_patch(
                Polygon(poly, closed=True, facecolor=cmap(0.2), alpha=0.18, lw=0, zorder=2)
            )
            keep = src != SRC_NEIGHBOUR
            if not np.all(keep):
                free, _ = clip_halfplanes(a[keep], b[keep], src[keep], window)
                if len(free):
                    ax.add_patch(
                        Polygon(
                            free,
                            closed=True,
                            fill=False,
                            ls="--",
                            lw=1.0,
                            edgecolor=cmap(0.2),
                            zorder=3,
                        )
                    )
        for i in range(len(poly)):
            segments.setdefault((int(lab[i]), first), []).append([poly[i - 1], poly[i]])
    for (label, first), segs in segments.items():
        style = _EDGE_STYLE.get(label, _EDGE_STYLE[SRC_OBSTACLE])
        ax.add_collection(
            LineCollection(
                segs,
                colors=style["color"],
                linewidths=style["lw"] * (1.0 if first else 0.6),
                linestyles=style.get("ls", "-"),
                alpha=1.0 if first else 0.35,
                zorder=3,
            )
        )
    if centres is not None:
        tt = np.linspace(data.traj.t0, data.traj.t_end, 100)
        ax.plot(*evaluate(data.traj, tt).T, color="tab:blue", lw=1.5, zorder=4)
        ax.scatter(
            centres[:, 0], centres[:, 1], c=np.arange(len(centres)), cmap=cmap, s=14, zorder=5
        )
    for jj, name in enumerate(data.names):
        q = _position_at(data, jj, d.stamp)
        if q is None:
            continue
        me = name == data.robot
        ax.add_patch(
            Circle(
                q,
                data.radius.get(name, 0.1),
                zorder=6,
                facecolor="tab:blue" if me else "0.5",
                alpha=0.8 if me else 0.5,
                edgecolor="black",
                lw=0.6,
            )
        )
        pts.append(q)
    seen = np.vstack(
        [r[4] for r in regions] + [np.atleast_2d(p) for p in pts] or [np.zeros((1, 2))]
    )
    lo, hi = seen.min(axis=0), seen.max(axis=0)
    pad = 0.08 * float((hi - lo).max()) + 0.3
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    n_nb = _neighbour_rows(d)
    ax.set_title(
        _title(
            data,
            f"regions of {data.robot} at t={d.stamp:.2f} s ({k_n} samples, {n_nb} neighbour rows)",
        )
    )
    ax.legend(
        handles=[
            Line2D([], [], **_EDGE_STYLE[SRC_OBSTACLE], label="obstacle halfspace"),
            Line2D([], [], **_EDGE_STYLE[SRC_NEIGHBOUR], label="neighbour halfspace"),
            Line2D([], [], **_EDGE_STYLE[SRC_RANGE], label="sensing range"),
            Line2D([], [], color=cmap(0.2), ls="--", label="first region without neighbours"),
            Line2D([], [], color="tab:blue", label="planned trajectory"),
        ],
        fontsize=7,
        loc="upper right",
    )
    fig.savefig(out)


def _position_at(data: RunData, j: int | None, t_s: float) -> np.ndarray | None:
    if j is None or not data.t.size:
        return None
    k = int(np.clip(np.searchsorted(data.t, t_s), 0, data.t.size - 1))
    if k > 0 and abs(data.t[k - 1] - t_s) < abs(data.t[k] - t_s):
        k -= 1
    q = data.p[k, j]
    return None if np.isnan(q[0]) else q


def _need_truth(data: RunData, kind: str) -> None:
    if not data.t.size:
        raise PlotError(f"{kind}: the recording has no world/truth samples")


def draw_modes(data: RunData, out: Path) -> None:
    """Each robot's path (or ``data.robot``'s alone) coloured by its planner mode at the time."""
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D

    Figure = require_matplotlib()
    _need_truth(data, "modes")
    if not data.modes:
        raise PlotError("modes: the recording has no diag with planner modes")
    fig = Figure(figsize=(7, 7), dpi=110)
    ax = fig.add_subplot()
    _draw_obstacles(ax, data.obstacles)
    seen = set()
    for j, name in enumerate(data.names):
        if (data.robot and name != data.robot) or name not in data.modes:
            continue
        stamps, seq = data.modes[name]
        order = np.argsort(stamps, kind="stable")
        stamps = np.asarray(stamps, float)[order]
        seq = [seq[i] for i in order]
        ok = np.all(np.isfinite(data.p[:, j]), axis=1)
        t, p = data.t[ok], data.p[ok, j]
        if len(t) < 2:
            continue
        k = np.clip(np.searchsorted(stamps, t[:-1], side="right") - 1, 0, len(seq) - 1)
        colours = [MODE_COLOURS.get(seq[i], "black") for i in k]
        seen.update(seq[i] for i in set(k.tolist()))
        segs = np.stack([p[:-1], p[1:]], axis=1)
        ax.add_collection(LineCollection(segs, colors=colours, linewidths=1.8, zorder=3))
        g = _final_goal(data, j)
        if g is not None:
            ax.plot(*g, marker="^", ms=8, color="black", ls="none", zorder=5)
            ax.annotate(name, g, fontsize=6, xytext=(3, 3), textcoords="offset points")
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(_title(data, "paths by planner mode (^ goal)"))
    ax.grid(True, lw=0.3)
    handles = [
        Line2D([], [], color=MODE_COLOURS[m], lw=2, label=m) for m in MODE_COLOURS if m in seen
    ]
    ax.legend(handles=handles, fontsize=7, loc="best")
    fig.savefig(out)


DRAW = {
    "paths": draw_paths,
    "xyt": draw_xyt,
    "velocity": draw_velocity,
    "regions": draw_regions,
    "modes": draw_modes,
}


def output_paths(out: str | Path, kinds) -> dict[str, Path]:
    """``OUT.png`` for one kind; ``OUT-<kind>.png`` for each of several."""
    out = Path(out)
    if len(kinds) == 1:
        return {kinds[0]: out}
    stem, suffix = out.with_suffix(""), out.suffix or ".png"
    return {k: stem.with_name(f"{stem.name}-{k}{suffix}") for k in kinds}


def plot_file(
    path: str | Path,
    out: str | Path,
    kind: str = "paths",
    *,
    robot: str | None = None,
    at_s: float | None = None,
) -> tuple[list[Path], dict]:
    """Draw ``kind`` (one of ``KINDS`` or ``all``) from a recording.

    Returns (files written, {kind: reason} for kinds skipped under ``all``). Raises PlotError
    when a single requested kind cannot be drawn, NotMcapError for a file that is not an MCAP.
    """
    require_matplotlib()
    kinds = list(KINDS) if kind == "all" else [kind]
    for k in kinds:
        if k not in DRAW:
            raise PlotError(f"--kind: expected one of {', '.join(KINDS)} or all, got {k!r}")
    data = load_run(
        path, regions="regions" in kinds, robot=robot, at_s=at_s, modes="modes" in kinds
    )
    if robot is not None and data.names and robot not in data.names:
        raise PlotError(
            f"--robot: no robot {robot!r} in the recording (robots: {', '.join(data.names)})"
        )
    written, skipped = [], {}
    for k, dst in output_paths(out, kinds).items():
        try:
            DRAW[k](data, dst)
        except PlotError as exc:
            if len(kinds) == 1:
                raise
            skipped[k] = str(exc)
            continue
        written.append(dst)
    return written, skipped
