"""``drho-world bench-cost``: what a fleet costs per simulated second, per process role, and how
the agents' cost grows with the fleet.

Each run is a ``launch`` run, through the launcher: lockstep at ``--rtf 1`` (real time at most),
recorded, capped at a fixed sim duration, one run at a time. The fleets are ``random-tour-N``
(``protocol.scenario``: N discs at one per 10 m^2, each through 8 random waypoints, so the
density, and with it the neighbours a robot has, stays the same whatever N) for each ``--robots``
N, then the ``--scenarios`` (``default``).

The pure part turns a run's row (``drho_world.bench.fleet.make_row``: every inspect key plus the
launcher's ``processes``, ``rtf`` and ``wall_s``) into a cost row (``cost_row``): per role
(agent, world, recorder) the mean and largest CPU s per sim s and the largest peak RSS, and the
recording's messages per sim s per key with robot names collapsed (``collapse_messages``) from
the counts ``count_from_start`` makes; then
the agents' cost against fleet size (``scaling``), the targets (``targets_met``), the JSON
(``bench_json``) and the table (``format_table``). ``CostRunner`` runs one spec through the
launcher; ``drho_world.bench.fleet.run_bench`` runs them all in order.

Units: CPU s (user + system, from /proc) per sim s, start-up included (the launcher's figure: a
process's whole CPU time over the run's sim duration; ``startup_cpu_s``, from ``StartTrack``,
says how much of it came before sim time began); MB; messages per sim s.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, replace
from pathlib import Path

from drho_world.bench.fleet import (
    BenchError,
    LauncherRunner,
    Progress,
    Report,
    RunSpec,
    number_cell,
    plan_runs,
)
from drho_world.procstat import ProcTrack

FAMILY = "random-tour"
DEFAULT_ROBOTS = (4, 8, 16, 32)
DEFAULT_SCENARIOS = ("default",)
DEFAULT_DURATION_S = 20.0
RTF = 1.0
ROLES = ("agent", "world", "recorder")
# The targets ("Sixteen robots in real time on two cores").
AGENT_MAX = 0.08  # CPU s per sim s, each agent (the mean of a run's agents)
WORLD_MAX = 0.1  # CPU s per sim s, with WORLD_AT robots and LiDAR
WORLD_AT = 16
RECORDER_MAX = 0.05  # CPU s per sim s
RECORDER_RSS_MAX_MB = 80.0
RTF_MIN = 0.95  # the fleet's real-time factor at --rtf 1 ...
RTF_UP_TO = 16  # ... for fleets of up to this many robots
FLAT_WITHIN = 0.2  # agent cost at every fleet size within 20 % of the smallest fleet's
_ROBOT_KEY = re.compile(r"^robot/([^/]+)/(.+)$")
EXIT_OK, EXIT_CRASH = 0, 3


def family_name(n: int) -> str:
    return f"{FAMILY}-{int(n)}"


def plan_cost_runs(
    robots=DEFAULT_ROBOTS, scenarios=DEFAULT_SCENARIOS, duration_s: float = DEFAULT_DURATION_S
) -> list[RunSpec]:
    """The runs: ``random-tour-N`` (seed 0) for each N of ``robots`` (ascending, once each),
    then ``scenarios`` in order (a random one at seed 0); each capped at ``duration_s`` sim s
    (``RunSpec.duration_s``: the smaller of the cap and the scenario's own duration). The
    family's runs come first: ``spec.index < len(set(robots))``."""
    try:
        cap = float(duration_s)
    except (TypeError, ValueError):
        cap = math.nan
    if not (math.isfinite(cap) and cap > 0):
        raise BenchError(f"--duration: expected a number of sim s > 0, got {duration_s!r}")
    sizes = sorted(set(robots))
    if not sizes or any(isinstance(n, bool) or not isinstance(n, int) or n < 2 for n in sizes):
        raise BenchError(f"--robots: expected fleet sizes >= 2, got {list(robots)!r}")
    names = [family_name(n) for n in sizes] + list(scenarios)
    return [replace(s, duration_s=min(cap, s.duration_s)) for s in plan_runs(names, seeds=1)]


# ---------------------------------------------------------------------------------------------
# Rows


def _mean(xs) -> float | None:
    xs = [float(x) for x in xs if x is not None]
    return sum(xs) / len(xs) if xs else None


def _round(x, digits: int = 4):
    return None if x is None else round(float(x), digits)


def role_figures(procs: list[dict]) -> dict:
    """One role's figures from its processes' launcher entries (``cpu_s_per_sim_s``,
    ``peak_rss_mb``, and the cost runner's ``startup_cpu_s``): ``processes``,
    ``cpu_per_sim_s_mean``, ``cpu_per_sim_s_max``, ``rss_mb_max``, ``startup_cpu_s_mean``
    (None where no process has the figure)."""
    cpu = [p.get("cpu_s_per_sim_s") for p in procs]
    cpu = [float(x) for x in cpu if x is not None]
    rss = [float(p["peak_rss_mb"]) for p in procs if p.get("peak_rss_mb") is not None]
    return {
        "processes": len(procs),
        "cpu_per_sim_s_mean": _round(_mean(cpu)),
        "cpu_per_sim_s_max": _round(max(cpu, default=None)),
        "rss_mb_max": _round(max(rss, default=None), 1),
        "startup_cpu_s_mean": _round(_mean(p.get("startup_cpu_s") for p in procs), 2),
    }


def collapse_messages(
    counts: dict, sim_s: float | None, robots: int | None = None
) -> tuple[dict, dict]:
    """Message counts per key (inspect's ``messages``) -> ``(per_s, total_per_s)``, messages per
    sim s per key, keys sorted. A robot's key ``robot/<name>/<leaf>`` is collapsed into
    ``robot/*/<leaf>``: in ``per_s`` the mean per robot (over ``robots``, the run's fleet, or the
    names seen when it is not given), in ``total_per_s`` the fleet's total; any other key has its
    own rate in both. Empty without a sim duration."""
    if not sim_s or sim_s <= 0:
        return {}, {}
    totals: dict[str, int] = {}
    names: dict[str, set] = {}
    for key, n in counts.items():
        m = _ROBOT_KEY.match(str(key))
        k = f"robot/*/{m.group(2)}" if m else str(key)
        totals[k] = totals.get(k, 0) + int(n)
        if m:
            names.setdefault(k, set()).add(m.group(1))
    seen = len(set().union(*names.values())) if names else 0
    fleet = robots if robots else seen
    per_s, total_per_s = {}, {}
    for k in sorted(totals):
        total = totals[k] / sim_s
        total_per_s[k] = round(total, 2)
        per_s[k] = round(total / fleet, 2) if k in names and fleet else round(total, 2)
    return per_s, total_per_s


def count_from_start(path: str | Path) -> tuple[dict, int]:
    """Messages per key in a recording from the first clock tick with sim time > 0 on, and how
    many came before it. Before, the world holds sim time at 0 while the fleet starts, and its
    clock and odometry go on at wall rate: counted with the rest, they would make a fleet that
    takes longer to start (a larger one, a busier machine) look as if it sent more per sim s."""
    from drho_world.recording.mcap_io import RunFile
    from protocol.errors import ProtocolError

    counts: dict[str, int] = {}
    before = 0
    started = False
    for m in RunFile(path).messages():
        if not started and m.key == "clock":
            try:
                started = float(m.decode().stamp) > 0.0
            except ProtocolError:
                pass
        if not started:
            before += 1
            continue
        counts[m.key] = counts.get(m.key, 0) + 1
    return counts, before


def cost_row(run: dict, family: bool, robots: int | None = None) -> dict:
    """A cost row from a run's row (``fleet.make_row``: the launcher's report, with
    ``processes``, ``duration_s``, ``messages``, ``robots``, ``rtf``, ``wall_s``,
    ``running_wall_s``; and the cost runner's ``messages_from_start`` and
    ``messages_before_start``, see ``count_from_start``): ``scenario``, ``name``, ``family`` (a
    ``random-tour-N`` run of ``--robots``), ``robots`` (``robots``, else the recording's),
    ``status``, ``sim_s``, ``rtf``, ``wall_s``, ``running_wall_s``, ``cpu_per_sim_s_total``
    (every process), ``roles``, ``messages_per_s`` (per robot for ``robot/*`` keys),
    ``messages_per_s_total``, ``messages_before_start``, ``record`` (and ``error`` when the run
    raised). Messages are counted from sim time's start where the runner counted them so, else
    the whole recording (inspect's ``messages``)."""
    procs = run.get("processes") or {}
    sim_s = run.get("duration_s")
    robots = robots or run.get("robots") or None
    counts = run.get("messages_from_start")
    if counts is None:
        counts = run.get("messages") or {}
    per_s, total_per_s = collapse_messages(counts, sim_s, robots)
    cpu = [p.get("cpu_s_per_sim_s") for p in procs.values()]
    row = {
        "scenario": run["scenario"],
        "name": run.get("name", run["scenario"]),
        "family": bool(family),
        "robots": robots,
        "status": run.get("status"),
        "sim_s": _round(sim_s, 3),
        "rtf": _round(run.get("rtf"), 3),
        "wall_s": run.get("wall_s"),
        "running_wall_s": run.get("running_wall_s"),
        "cpu_per_sim_s_total": (
            _round(sum(float(x) for x in cpu if x is not None))
            if any(x is not None for x in cpu)
            else None
        ),
        "roles": {
            role: role_figures([p for p in procs.values() if p.get("role") == role])
            for role in ROLES
        },
        "messages_per_s": per_s,
        "messages_per_s_total": total_per_s,
        "messages_before_start": run.get("messages_before_start"),
        "record": run.get("record"),
    }
    if run.get("error"):
        row["error"] = run["error"]
    return row


def cost_rows(runs: list[dict], specs: list[RunSpec], family_runs: int) -> list[dict]:
    """The cost rows of ``fleet.run_bench``'s rows for ``specs`` (in order; the first
    ``family_runs`` specs are the family's, as ``plan_cost_runs`` plans them)."""
    return [
        cost_row(run, spec.index < family_runs, spec.robots)
        for run, spec in zip(runs, specs, strict=False)
    ]


def crashed(row: dict) -> bool:
    """A run that did not run to its end: 0 (every robot arrived) and 1 (a goal missed: every
    capped run that stops before the robots are done) are runs that ran."""
    return row.get("status") not in (0, 1)


def exit_status(rows: list[dict]) -> int:
    return EXIT_CRASH if any(crashed(r) for r in rows) else EXIT_OK


def _agent(row: dict) -> float | None:
    return row["roles"]["agent"]["cpu_per_sim_s_mean"]


def scaling(rows: list[dict]) -> list[dict]:
    """The agents' cost against fleet size: per family run that ran (ascending robots),
    ``robots``, ``scenario``, ``agent_cpu_per_sim_s_mean`` and ``ratio``, its quotient by the
    smallest fleet's (None without a figure)."""
    fam = sorted(
        (r for r in rows if r.get("family") and not crashed(r)), key=lambda r: r["robots"] or 0
    )
    base = next((_agent(r) for r in fam if _agent(r)), None)
    return [
        {
            "robots": r["robots"],
            "scenario": r["scenario"],
            "agent_cpu_per_sim_s_mean": _agent(r),
            "ratio": _round(_agent(r) / base, 3) if base and _agent(r) is not None else None,
        }
        for r in fam
    ]


def _all(values, ok) -> bool | None:
    values = [v for v in values if v is not None]
    return all(ok(v) for v in values) if values else None


def targets_met(rows: list[dict]) -> dict:
    """The issue's targets, each True, False or None (no run to judge it by), over the runs that
    ran: every run's agent mean; the world at WORLD_AT robots (the family's run); the recorder's
    CPU and RSS in every run; the real-time factor of every fleet of up to RTF_UP_TO robots;
    the agent cost at every fleet size within FLAT_WITHIN of the smallest fleet's."""
    ran = [r for r in rows if not crashed(r)]

    def fig(rs, role, key):
        return [r["roles"][role][key] for r in rs]

    at = [r for r in ran if r.get("family") and r["robots"] == WORLD_AT]
    ratios = [s["ratio"] for s in scaling(rows)]
    return {
        f"agent<={AGENT_MAX:g}": _all(fig(ran, "agent", "cpu_per_sim_s_mean"), _le(AGENT_MAX)),
        f"world<={WORLD_MAX:g} at {WORLD_AT}": _all(
            fig(at, "world", "cpu_per_sim_s_mean"), _le(WORLD_MAX)
        ),
        f"recorder<={RECORDER_MAX:g}": _all(
            fig(ran, "recorder", "cpu_per_sim_s_mean"), _le(RECORDER_MAX)
        ),
        f"recorder<={RECORDER_RSS_MAX_MB:g}MB": _all(
            fig(ran, "recorder", "rss_mb_max"), _le(RECORDER_RSS_MAX_MB)
        ),
        f"rtf>={RTF_MIN:g} up to {RTF_UP_TO}": _all(
            [r["rtf"] for r in ran if (r["robots"] or 0) <= RTF_UP_TO], lambda x: x >= RTF_MIN
        ),
        f"agent flat within {100 * FLAT_WITHIN:g}%": (
            _all(ratios, lambda x: abs(x - 1.0) <= FLAT_WITHIN + 1e-9)
            if sum(x is not None for x in ratios) >= 2
            else None
        ),
    }


def _le(limit: float):
    return lambda x: x <= limit + 1e-9


def bench_json(rows: list[dict], duration_s: float) -> dict:
    """``{"bench": "cost", "machine", "commit", "family", "rtf_target", "duration_s", "rows",
    "scaling", "targets"}``; ``duration_s`` is the cap per run (sim s)."""
    from protocol.provenance import provenance

    return {
        "bench": "cost",
        **provenance(),
        "family": FAMILY,
        "rtf_target": RTF,
        "duration_s": float(duration_s),
        "rows": rows,
        "scaling": scaling(rows),
        "targets": targets_met(rows),
    }


# ---------------------------------------------------------------------------------------------
# Text


def _aligned(rows: list[tuple[str, ...]], left: int = 1) -> list[str]:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return [
        "  ".join(
            c.ljust(widths[i]) if i < left else c.rjust(widths[i]) for i, c in enumerate(r)
        ).rstrip()
        for r in rows
    ]


COLUMNS = (
    "scenario",
    "robots",
    "sim s",
    "rtf",
    "agent mean",
    "agent max",
    "agent start-up s",
    "world",
    "recorder",
    "fleet",
    "agent MB",
    "world MB",
    "recorder MB",
)


def run_cells(r: dict) -> tuple[str, ...]:
    """One run's cells, in ``COLUMNS`` order (the text table and the docs table)."""
    a, w, rec = (r["roles"][k] for k in ROLES)
    return (
        r["scenario"] + (" (crashed)" if crashed(r) else ""),
        number_cell(r["robots"], 3),
        number_cell(r["sim_s"], 1),
        number_cell(r["rtf"], 2),
        number_cell(a["cpu_per_sim_s_mean"], 3),
        number_cell(a["cpu_per_sim_s_max"], 3),
        number_cell(a.get("startup_cpu_s_mean"), 2),
        number_cell(w["cpu_per_sim_s_mean"], 3),
        number_cell(rec["cpu_per_sim_s_mean"], 3),
        number_cell(r["cpu_per_sim_s_total"], 2),
        number_cell(a["rss_mb_max"], 0),
        number_cell(w["rss_mb_max"], 0),
        number_cell(rec["rss_mb_max"], 0),
    )


def rate_cell(row: dict, key: str) -> str:
    """Messages per sim s on ``key``: per robot, and the fleet's total, for ``robot/*`` keys."""
    per, total = row["messages_per_s"].get(key), row["messages_per_s_total"].get(key)
    if per is None:
        return "-"
    if key.startswith("robot/*/"):
        return f"{per:.1f} ({total:.0f})"
    return f"{per:.1f}"


def targets_text(t: dict) -> str:
    return ", ".join(f"{k} {'yes' if v else ('n/a' if v is None else 'NO')}" for k, v in t.items())


def format_table(doc: dict) -> str:
    """The bench's text: one line per run, the messages per sim s per key and run, the agents'
    cost against fleet size, the targets, the machine and commit."""
    rows = doc["rows"]
    out = [
        f"cost bench: lockstep at --rtf {doc['rtf_target']:g}, at most {doc['duration_s']:g} sim "
        "s per run; CPU s per sim s (start-up included), peak RSS MB",
        "",
        *_aligned([COLUMNS, *(run_cells(r) for r in rows)]),
    ]
    keys = sorted({k for r in rows for k in r["messages_per_s"]})
    if keys:
        out += ["", "messages per sim s (robot/* keys: per robot, and the fleet's total):"]
        head = ("key", *(f"{r['scenario']}" for r in rows))
        out += _aligned([head, *((k, *(rate_cell(r, k) for r in rows)) for k in keys)])
    sc = doc["scaling"]
    if sc:
        n0 = sc[0]["robots"]
        out += [
            "",
            f"agent cost vs fleet size ({doc['family']}-N; mean agent CPU s per sim s; target: "
            f"flat within {100 * FLAT_WITHIN:g} %):",
        ]
        out += _aligned(
            [
                ("robots", "agent mean", f"ratio to {n0}"),
                *(
                    (
                        str(s["robots"]),
                        number_cell(s["agent_cpu_per_sim_s_mean"], 3),
                        number_cell(s["ratio"], 2),
                    )
                    for s in sc
                ),
            ],
            left=0,
        )
    out += [
        "",
        f"targets: {targets_text(doc['targets'])}",
        f"machine: {doc['machine']}; commit: {doc['commit'] or 'not recorded'}",
    ]
    return "\n".join(out)


class CostProgress(Progress):
    """The fleet bench's progress, each run's end said as ``ran`` or ``crashed``: a capped run
    whose robots are still under way is a goal missed to the launcher, and a result here."""

    def end(self, row: dict) -> None:
        self.done += 1
        spec, self.current = self.current, None
        name = spec.name if spec is not None else row.get("name")
        what = "crashed" if crashed(row) else "ran"
        sim = row.get("duration_s")
        rtf = row.get("rtf")
        said = f"{what}, {sim:.1f} sim s" if sim else what
        said += f" at {rtf:.2f} x real time" if rtf else ""
        self._write(
            f"bench [{self.done}/{self.total}] {name}: {said}  elapsed {self._elapsed()}",
            final=True,
        )


# ---------------------------------------------------------------------------------------------
# The real runner


@dataclass
class StartTrack(ProcTrack):
    """A ``ProcTrack`` that keeps its first CPU sample: the launcher samples its children from
    the moment the fleet runs (every agent up, sim time 0), so that is the CPU a process spent
    starting (imports, sessions, waiting for the others)."""

    first_cpu_s: float | None = None

    def update(self, pid: int) -> None:
        super().update(pid)
        if self.first_cpu_s is None and self.first_rss_mb is not None:
            self.first_cpu_s = self.cpu_s


class CostRunner(LauncherRunner):
    """Runs a spec as ``launch`` does by default: lockstep at ``--rtf 1``, capped at the spec's
    duration. Each process's entry in the report's ``processes`` gets ``startup_cpu_s`` (see
    ``StartTrack``), and the report the recording's ``messages_from_start`` and
    ``messages_before_start`` (see ``count_from_start``)."""

    def __init__(self, out_dir: str | Path, start_timeout_s: float = 60.0, rtf: float = RTF):
        super().__init__(out_dir, start_timeout_s=start_timeout_s)
        self.rtf = rtf
        self._tag = f"cost-{os.getpid()}"

    def options(self, spec: RunSpec, record: Path, log_dir: Path):
        opts = super().options(spec, record, log_dir)
        opts.lockstep, opts.rtf, opts.duration_s = True, self.rtf, spec.duration_s
        return opts

    def launcher(self, opts, out):
        from drho_world.launcher import Launcher

        class CostLauncher(Launcher):
            def _spawn(self, role: str, name: str, argv: list[str]):
                child = super()._spawn(role, name, argv)
                child.track = StartTrack()
                return child

        return CostLauncher(opts, out=out)

    def finish(self, launcher, report: Report | None, record: Path) -> Report | None:
        if report is not None:
            for c in launcher.children:
                entry = report.get("processes", {}).get(c.name)
                first = getattr(c.track, "first_cpu_s", None)
                if entry is not None and first is not None:
                    entry["startup_cpu_s"] = round(first, 2)
            report["messages_from_start"], report["messages_before_start"] = count_from_start(
                record
            )
        return report
