"""A bench's JSON as its markdown table in ``docs/benchmarks.md``.

``python -m drho_world.bench.report BENCH.json [...]`` prints each table; ``--docs FILE`` writes
each into FILE instead, in place of the block of its bench kind: between
``<!-- bench-table:KIND ... -->`` and ``<!-- end bench-table:KIND -->``. The fleet bench
(``drho-world bench``) keeps its original pair, ``<!-- bench-table: ... -->`` and
``<!-- end bench-table -->``.

Every bench JSON says which bench wrote it (``"bench"``: world, planner, perception, crowd,
cost, stress) and
where it ran (``"machine"``, ``"commit"``); the fleet bench's, which has no ``"bench"`` key, and
older JSONs without one are recognised by their keys. The report reads JSON only, so it imports
neither bench.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path

from drho_world.bench.fleet import number_cell

KINDS = ("fleet", "world", "planner", "perception", "crowd", "cost", "stress")
COMMANDS = {
    "fleet": "drho-world bench",
    "world": "drho-world bench-world",
    "planner": "drho-agent bench-planner",
    "perception": "drho-agent bench-perception",
    "crowd": "drho-agent bench-crowd",
    "cost": "drho-world bench-cost",
    "stress": "drho-world bench stress",
}
MARKER = "<!-- bench-table:"  # the fleet block's start: MARKER, then a space
END = "<!-- end bench-table -->"  # the fleet block's end
PLANNER_MAX_LINES = 20

COLUMNS = (
    "scenario",
    "runs",
    "success",
    "collisions",
    "min clearance m",
    "makespan s",
    "lower bound s",
    "ratio",
    "stalled",
)


class ReportError(ValueError):
    """A bench JSON or docs file that cannot be used."""


def _table(columns, rows) -> list[str]:
    return [
        "| " + " | ".join(columns) + " |",
        "|" + "|".join("---" for _ in columns) + "|",
        *("| " + " | ".join(r) + " |" for r in rows),
    ]


def _head(doc: dict, what: str) -> str:
    return (
        f"Machine: {doc.get('machine') or 'not recorded'}. "
        f"Commit: {doc.get('commit') or 'not recorded'}. {what}"
    )


def _fallbacks(counts: dict) -> str:
    """Cycles per fallback label, the ones that planned normally (``none``) left out."""
    other = {k: v for k, v in sorted(counts.items()) if k != "none" and v}
    return ", ".join(f"{k} {v}" for k, v in other.items()) or "0"


# -- the benches -------------------------------------------------------------------------------


def _fleet(doc: dict) -> str:
    rows = [
        (
            f"**{s['scenario']}**" if s["scenario"] == "all" else s["scenario"],
            str(s["runs"]),
            f"{s['success']}/{s['runs']}",
            number_cell(s["collisions"], 0),
            number_cell(s["min_clearance_m"], 3),
            number_cell(s["makespan_s"], 1),
            number_cell(s["lower_bound_s"], 1),
            number_cell(s["makespan_ratio"], 2),
            number_cell(s["stalled"], 0),
        )
        for s in doc["summary"]
    ]
    head = _head(doc, f"{len(doc.get('runs', []))} runs in lockstep.")
    return "\n".join([head, "", *_table(COLUMNS, rows)])


def _world(doc: dict) -> str:
    dt = float(doc["physics_dt_s"])
    rows = [
        (
            str(r["robots"]),
            "on" if r["lidar"] else "off",
            number_cell(float(r["sim_s"]), 1),
            number_cell(float(r["step_s_per_sim_s"]), 3),
            number_cell(float(r["total_s_per_sim_s"]), 3),
            number_cell(float(r["rtf_max"]), 1),
            f"{r['rays'] / r['sim_s']:.0f}",
            str(r["contacts"]),
        )
        for r in doc["rows"]
    ]
    head = _head(
        doc,
        f"Physics {1 / dt:.0f} Hz; circle-N discs on scripted straight lines; one thread, wall s.",
    )
    columns = (
        "robots",
        "lidar",
        "sim s",
        "step s per sim s",
        "total s per sim s",
        "max RTF",
        "rays per sim s",
        "contacts",
    )
    return "\n".join([head, "", *_table(columns, rows)])


PLANNER_PHASES = (
    ("feedback", "feedback_ms"),
    ("prep", "preparation_ms"),
    ("pred", "prediction_ms"),
    ("contr", "contraction_ms"),
    ("build", "build_ms"),
    ("solve", "solve_ms"),
)


def _planner_groups(rows: list[dict]) -> tuple[tuple[str, ...], list[list[dict]]]:
    """The rows grouped by the finest of order / safety / neighbours / obstacles that gives at
    most ``PLANNER_MAX_LINES`` lines, in the order they come."""
    levels = (
        ("order", "safety", "neighbours", "obstacles"),
        ("order", "safety", "neighbours"),
        ("order", "safety"),
        ("order",),
        (),
    )
    for keys in levels:
        groups: dict[tuple, list[dict]] = {}
        for r in rows:
            groups.setdefault(tuple(r[k] for k in keys), []).append(r)
        if len(groups) <= PLANNER_MAX_LINES:
            return keys, list(groups.values())
    raise AssertionError("unreachable: the last level is one group")


def _values(group: list[dict], key: str) -> str:
    vals = sorted({r[key] for r in group})
    return ", ".join(str(v) for v in vals)


def _worst(group: list[dict], phase: str, q: str):
    vals = [r[phase][q] for r in group if r[phase][q] is not None]
    return max(vals) if vals else None


def _planner(doc: dict) -> str:
    rows = doc["rows"]
    if not rows:
        raise ReportError("no rows")
    keys, groups = _planner_groups(rows)
    lines = []
    for g in groups:
        fallbacks: dict[str, int] = {}
        for r in g:
            for k, v in r["fallbacks"].items():
                fallbacks[k] = fallbacks.get(k, 0) + v
        cells = [
            _values(g, "order"),
            _values(g, "safety"),
            _values(g, "neighbours"),
            _values(g, "obstacles"),
            str(max(r["constraints"] for r in g)),
            str(max(r["iterations"] for r in g)),
        ]
        for _, phase in PLANNER_PHASES:
            p50, p95 = (number_cell(_worst(g, phase, q), 2) for q in ("p50", "p95"))
            cells.append(f"{p50} / {p95}")
        cells.append(number_cell(_worst(g, "other_solve_ms", "p50"), 3))
        cells.append(_fallbacks(fallbacks))
        lines.append(tuple(cells))
    cycles = doc.get("cycles")
    what = (
        f"{len(rows)} problem families, {cycles if cycles is not None else '?'} cycles each "
        f"(seed {doc.get('seed', '?')}); wall ms, p50 / p95 over the cycles"
    )
    if len(keys) < 4:
        what += (
            "; each line is the slowest of the families it lists (the largest of their p50s "
            "and p95s, QP rows and iterations; their fallbacks summed)"
        )
    columns = (
        "n",
        "safety",
        "nb",
        "obs",
        "QP rows",
        "it",
        *(f"{name} p50 / p95" for name, _ in PLANNER_PHASES),
        "daqp p50",
        "fallbacks",
    )
    return "\n".join([_head(doc, what + "."), "", *_table(columns, lines)])


def _perception(doc: dict) -> str:
    rows = [
        (
            r["scene"],
            r["method"],
            number_cell(float(r["noise_m"]), 3),
            "on" if r["compensation"] else "off",
            number_cell(float(r["coverage"]), 4),
            number_cell(float(r["excess"]), 3),
            str(r["false_obstacles"]),
            str(r["missed_obstacles"]),
            number_cell(float(r["scan_ms"]["p50"]), 3),
            number_cell(float(r["scan_ms"]["p95"]), 3),
            str(r["map_size"]),
        )
        for r in doc["rows"]
    ]
    settings = ", ".join(
        f"{label} {doc[k]}{unit}"
        for label, k, unit in (
            ("robot", "robot", ""),
            ("compensation", "compensation_mode", ""),
            ("odometry noise σ", "odom_noise_m", " m"),
            ("noise seed", "seed", ""),
            ("at most", "max_scans", " scans a drive"),
        )
        if doc.get(k) is not None
    )
    what = f"Default method {doc['default_method']}" + (f"; {settings}" if settings else "") + "."
    columns = (
        "scene",
        "method",
        "noise m",
        "comp",
        "coverage",
        "excess",
        "false",
        "missed",
        "p50 ms",
        "p95 ms",
        "map",
    )
    out = [_head(doc, what), "", *_table(columns, rows)]
    targets = doc.get("targets")
    if targets:
        said = ", ".join(
            f"{k} {'yes' if v else ('n/a' if v is None else 'NO')}" for k, v in targets.items()
        )
        out += ["", f"Targets of {doc['default_method']} at σ = 1 cm, compensation on: {said}."]
    return "\n".join(out)


CROWD_COLUMNS = (
    "scenario",
    "reached",
    "makespan s",
    "mean arrival s",
    "min separation m",
    "min obstacle gap m",
    "fallbacks",
    "sim s",
    "CPU s",
)


def _crowd_row(r: dict) -> tuple:
    return (
        r["scenario"],
        f"{r['reached']}/{r['robots']}",
        number_cell(r["makespan_s"], 2),
        number_cell(r["mean_arrival_s"], 2),
        number_cell(r["min_separation_m"], 3),
        number_cell(r["min_obstacle_clearance_m"], 3),
        _fallbacks(r["fallbacks"]),
        number_cell(float(r["sim_s"]), 1),
        number_cell(float(r["cpu_s"]), 1),
    )


def _crowd(doc: dict) -> str:
    cfg = doc.get("planner_config")
    planner = f"planner overrides {cfg}" if cfg else "default planner parameters"
    if "runs" not in doc:  # one run
        what = f"Headless, in lockstep, {planner}."
        return "\n".join([_head(doc, what), "", *_table(CROWD_COLUMNS, [_crowd_row(doc)])])
    s = doc["summary"]
    what = (
        f"{doc['scenario']}, starts jittered by up to {doc['jitter_m']:g} m per axis, "
        f"{s['runs']} layouts; headless, in lockstep, {planner}"
        + ("; stopped before the end" if doc.get("stopped") else "")
        + (f"; {doc['failure']}" if doc.get("failure") else "")
        + "."
    )

    def sec(x) -> str:
        return "-" if x is None else f"{x:.2f} s"

    spread = (
        f"Every robot reached in {s['all_reached']} of {s['runs']} runs; makespan mean "
        f"{sec(s['makespan_mean_s'])}, median {sec(s['makespan_median_s'])}, "
        f"{sec(s['makespan_min_s'])} to {sec(s['makespan_max_s'])}"
        + (f" ({s['makespan_unfinished']} unfinished)" if s["makespan_unfinished"] else "")
        + f"; mean arrival {sec(s['mean_arrival_s'])}; smallest separation "
        f"{number_cell(s['min_separation_m'], 3)} m."
    )
    rows = [_crowd_row(r) for r in doc["runs"]]
    return "\n".join([_head(doc, what), "", *_table(CROWD_COLUMNS, rows), "", spread])


# The cost bench's columns (the cells are its own, ``cost.run_cells``), worded for the docs.
COST_COLUMNS = (
    "scenario",
    "robots",
    "sim s",
    "rtf",
    "agent CPU per sim s, mean",
    "agent max",
    "agent start-up CPU s",
    "world",
    "recorder",
    "fleet",
    "agent MB",
    "world MB",
    "recorder MB",
)


def _cost(doc: dict) -> str:
    from drho_world.bench.cost import rate_cell, run_cells, targets_text

    runs = doc["rows"]
    lines = [run_cells(r) for r in runs]
    extras = sorted({r["scenario"] for r in runs if not r["family"]})
    what = (
        f"{doc['family']}-N fleets (seed 0)"
        + (f" and {', '.join(extras)}" if extras else "")
        + f", each a `launch` run in lockstep at --rtf {doc['rtf_target']:g}, capped at "
        f"{doc['duration_s']:g} sim s, one at a time. CPU s (user + system) per sim s per "
        "process, start-up included; peak RSS MB; fleet: every process's CPU s per sim s."
    )
    out = [_head(doc, what), "", *_table(COST_COLUMNS, lines)]
    keys = sorted({k for r in runs for k in r["messages_per_s"]})
    if keys:
        out += [
            "",
            "Messages per sim s, by key (`robot/*/...`: per robot, and in brackets the "
            "fleet's total):",
            "",
            *_table(
                ("key", *(r["scenario"] for r in runs)),
                [(f"`{k}`", *(rate_cell(r, k) for r in runs)) for k in keys],
            ),
        ]
    scaling = doc["scaling"]
    if scaling:
        n0 = scaling[0]["robots"]
        out += [
            "",
            f"Agent cost against fleet size ({doc['family']}-N, the mean agent's CPU s per sim "
            "s; the target: flat within 20 %):",
            "",
            *_table(
                ("robots", "agent CPU per sim s", f"ratio to {n0} robots"),
                [
                    (
                        str(s["robots"]),
                        number_cell(s["agent_cpu_per_sim_s_mean"], 3),
                        number_cell(s["ratio"], 2),
                    )
                    for s in scaling
                ],
            ),
        ]
    out += ["", f"Targets: {targets_text(doc['targets'])}."]
    return "\n".join(out)


STRESS_COLUMNS = (
    "seed",
    "robots",
    "obstacles",
    "success",
    "reached",
    "contacts",
    "min clearance m",
    "makespan s",
    "lower bound s",
    "ratio",
    "worst robot ratio",
)


def _stress(doc: dict) -> str:
    from drho_world.bench.stress import crash_line, row_cells, stuck_line, summary_line

    rows = doc["rows"]
    cap = f", capped at {doc['duration_s']:g} sim s" if doc.get("duration_s") else ""
    forced = f", {doc['robots']} robots each" if doc.get("robots") else ""
    what = (
        f"{doc['family']}-<seed> for seeds {doc['first_seed']}-"
        f"{doc['first_seed'] + doc['seeds'] - 1}{forced}, each a fleet in lockstep{cap}; ratio: "
        "makespan over the slowest robot's straight-line bound; worst robot ratio: the largest "
        "of an arrived robot's time to goal over its own bound."
    )
    out = [_head(doc, what), "", *_table(STRESS_COLUMNS, [row_cells(r) for r in rows])]
    stuck = [stuck_line(r, s) for r in rows for s in r["not_arrived"]]
    out += ["", "Not arrived:" + ("" if stuck else " none.")]
    if stuck:
        out += ["", *(f"- {line}" for line in stuck)]
    crashed = [crash_line(r, logs=False) for r in rows if not r["ran_as_intended"]]
    if crashed:
        out += ["", "Crashed:", "", *(f"- {line}" for line in crashed)]
    out += ["", summary_line(doc["summary"]) + "."]
    return "\n".join(out)


RENDERERS: dict[str, Callable[[dict], str]] = {
    "fleet": _fleet,
    "world": _world,
    "planner": _planner,
    "perception": _perception,
    "crowd": _crowd,
    "cost": _cost,
    "stress": _stress,
}


def kind_of(doc, source: str = "bench JSON") -> str:
    """Which bench wrote ``doc``: its ``"bench"`` key, else told by its keys."""
    if not isinstance(doc, dict):
        raise ReportError(f"{source}: expected a JSON object, got {type(doc).__name__}")
    kind = doc.get("bench")
    if kind is None:
        if "jitter_m" in doc or "makespan_s" in doc:
            kind = "crowd"
        elif "physics_dt_s" in doc:
            kind = "world"
        elif "default_method" in doc:
            kind = "perception"
        elif "scaling" in doc:
            kind = "cost"
        elif "rows" in doc:
            kind = "planner"
        elif "runs" in doc or "summary" in doc:
            kind = "fleet"
        else:
            raise ReportError(
                f"{source}: not a bench JSON (no 'bench' key, and its keys "
                f"{sorted(doc)[:6]} match none of {', '.join(RENDERERS)})"
            )
    if kind not in RENDERERS:
        raise ReportError(
            f"{source}: unknown bench {kind!r}; expected one of {', '.join(RENDERERS)}"
        )
    return kind


def markdown(doc, source: str = "bench JSON") -> str:
    """The table of any bench's JSON, headed by its machine and commit."""
    kind = kind_of(doc, source)
    try:
        return RENDERERS[kind](doc)
    except KeyError as exc:
        raise ReportError(f"{source}: not a {COMMANDS[kind]} JSON (missing {exc})") from None
    except (TypeError, ValueError, AttributeError, ZeroDivisionError) as exc:
        raise ReportError(f"{source}: not a {COMMANDS[kind]} JSON ({exc})") from None


def markers(kind: str) -> tuple[Callable[[str], bool], str]:
    """``(is_start(line), end_line)`` of the docs block of ``kind``."""
    if kind not in RENDERERS:
        raise ReportError(f"unknown bench {kind!r}; expected one of {', '.join(RENDERERS)}")
    if kind == "fleet":

        def is_start(line: str) -> bool:
            rest = line[len(MARKER) :] if line.startswith(MARKER) else None
            return rest is not None and (rest[:1].isspace() or rest.split()[:1] == ["fleet"])

        return is_start, END

    def is_start(line: str) -> bool:
        return line.startswith(MARKER) and line[len(MARKER) :].split()[:1] == [kind]

    return is_start, f"<!-- end bench-table:{kind} -->"


def replace_table(text: str, table: str, source: str = "docs", kind: str = "fleet") -> str:
    """``text`` with the block of ``kind`` (from its marker line to its end marker) set to
    ``table``; without an end marker the table goes in after the marker line."""
    is_start, end_line = markers(kind)
    lines = text.splitlines()
    start = next((i for i, line in enumerate(lines) if is_start(line)), None)
    if start is None:
        want = MARKER + (" ..." if kind == "fleet" else kind)
        raise ReportError(f"{source}: no {kind} bench block (a line starting with {want!r})")
    end = next((i for i in range(start + 1, len(lines)) if lines[i].strip() == end_line), None)
    tail = lines[end + 1 :] if end is not None else lines[start + 1 :]
    return "\n".join(lines[: start + 1] + ["", table, "", end_line] + tail) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m drho_world.bench.report",
        description="Bench JSONs as markdown tables, each headed by its machine and commit.",
    )
    ap.add_argument(
        "json",
        metavar="BENCH.json",
        nargs="+",
        help="the --json output of drho-world bench (stress too), bench-world or bench-cost, or of "
        "drho-agent bench-planner, bench-perception or bench-crowd",
    )
    ap.add_argument(
        "--docs",
        metavar="FILE",
        help="write each table into FILE, in place of the block of its bench kind",
    )
    args = ap.parse_args(argv)
    try:
        tables = []
        for name in args.json:
            doc = json.loads(Path(name).read_text())
            tables.append((kind_of(doc, name), markdown(doc, name)))
        if args.docs:
            path = Path(args.docs)
            text = path.read_text()
            for kind, table in tables:
                text = replace_table(text, table, args.docs, kind)
            path.write_text(text)
        else:
            print("\n\n".join(table for _, table in tables))
    except (OSError, json.JSONDecodeError, ReportError) as exc:
        print(f"report: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
