"""The bench: many scenarios (x seeds) run as fleets in lockstep, one table of their metrics.

The pure part plans the runs (``plan_runs``: suites and names -> ``RunSpec``), turns each run's
inspect report into a row (``make_row``), aggregates rows per scenario (``aggregate``) and formats
the table and JSON. Running is delegated to a *runner*, a callable ``RunSpec -> (exit status,
inspect report or None)``: ``LauncherRunner`` starts the real fleet through the launcher; tests
inject a fake one. ``run_bench`` joins the two and reports progress.

Row keys: ``scenario`` (the bench name, e.g. ``random-swap-10``), ``seed``, ``random``, ``name``
(what was launched, ``random-swap-10-s2``), ``status`` (the launcher's exit status: 0 success,
1 collision or goal missed, 2 scenario error, 3 crash), ``record``, every inspect key, then
``lower_bound_s``, ``makespan_ratio`` and ``stalled`` (inspect's list of stalled robots).
Rows of a variant (a ``suites.Variant``: impairment, real time, CPUs, a fault) also say how they
were launched: ``label`` (the table's row; the scenario's name for a plain run), ``variant``
(impair, lockstep, rtf, cpus, fault), ``expected_deaths`` (a killed agent), ``ran_as_intended``
(not a crash: status 0 or 1, or 3 with exactly the expected agents dead) and ``success``; for a
row with expected deaths, every surviving robot reached with no contact (``inspect_success``
keeps inspect's own verdict, which counts the killed robot too), and ``makespan_s`` is the last
survivor's time to its goal (its ratio is still to the whole fleet's bound).
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from drho_world.bench.suites import (
    Variant,
    expand,
    lower_bound_s,
    makespan_ratio,
    suite_names,
)
from drho_world.launcher import Fault
from protocol.impair import ImpairError, parse_specs
from protocol.scenario import ScenarioError, is_random_scenario, load_scenario, seeded_name

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_CRASH = 0, 1, 2, 3


class BenchError(ValueError):
    """Bad bench arguments (an unknown scenario or suite, a bad seed count)."""


@dataclass(frozen=True)
class RunSpec:
    """One run: bench scenario ``scenario`` with ``seed`` (launched as ``name``)."""

    index: int
    scenario: str
    seed: int
    random: bool
    name: str
    robots: int
    lower_bound_s: float
    duration_s: float
    # How it is launched (the defaults: a plain bench run, lockstep as fast as possible).
    label: str | None = None
    impair: tuple[str, ...] = ()
    lockstep: bool = True
    rtf: float = 0.0
    cpus: tuple[int, ...] | None = None
    fault: Fault | None = None

    @property
    def row_label(self) -> str:
        """The table's row this run counts in: its label, or the scenario."""
        return self.label or self.scenario

    @property
    def expected_deaths(self) -> tuple[str, ...]:
        """The agents that die by design (killed by the run's fault)."""
        return (self.fault.robot,) if self.fault and self.fault.kind == "kill" else ()


Report = dict
Runner = Callable[[RunSpec], "tuple[int, Report | None]"]


def plan_runs(targets: Iterable[str], seeds: int = 1) -> list[RunSpec]:
    """Suites and scenario names -> the runs: a random scenario once per seed ``0..seeds-1``, a
    fixed one once (with its own seed). Every scenario is loaded (and so validated) here."""
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise BenchError(f"--seeds: expected an integer >= 1, got {seeds!r}")
    items = expand(list(targets))
    if not items:
        raise BenchError("expected at least one suite or scenario")
    runs: list[RunSpec] = []
    for item in items:
        v = item if isinstance(item, Variant) else None
        base = v.scenario if v is not None else item
        random = is_random_scenario(base)
        for seed in range(seeds) if random else [None]:
            try:
                sc = load_scenario(base, seed=seed)
            except ScenarioError as exc:
                suites = ", ".join(suite_names())
                raise BenchError(f"{exc} (suites: {suites})") from None
            launch = {}
            if v is not None:
                _check_variant(v, [r.name for r in sc.robots])
                launch = dict(
                    label=v.label,
                    impair=v.impair,
                    lockstep=v.lockstep,
                    rtf=v.rtf,
                    cpus=v.cpus,
                    fault=v.fault,
                )
            runs.append(
                RunSpec(
                    index=len(runs),
                    scenario=base,
                    seed=sc.seed,
                    random=random,
                    name=seeded_name(base, sc.seed) if random else base,
                    robots=len(sc.robots),
                    lower_bound_s=round(lower_bound_s(sc), 4),
                    duration_s=sc.duration_s,
                    **launch,
                )
            )
    return runs


def _check_variant(v: Variant, robots: list[str]) -> None:
    """Refuse a row its launch would refuse: bad impair specs, a fault on no robot, bad CPUs."""
    try:
        keys = [s.key for s in parse_specs(v.impair)]
    except ImpairError as exc:
        raise BenchError(f"{v.label}: {exc}") from None
    if len(set(keys)) != len(keys):
        raise BenchError(f"{v.label}: impair: each key once; got {list(v.impair)}")
    if v.fault is not None and v.fault.robot not in robots and v.fault.robot != "*":
        raise BenchError(f"{v.label}: fault: no robot {v.fault.robot!r} in {v.scenario!r}")
    if v.cpus is not None and (not v.cpus or any(c < 0 for c in v.cpus)):
        raise BenchError(f"{v.label}: cpus: expected CPU numbers >= 0; got {v.cpus!r}")
    if not (math.isfinite(v.rtf) and v.rtf >= 0):
        raise BenchError(f"{v.label}: rtf: expected a number >= 0; got {v.rtf!r}")


def _empty_report() -> Report:
    """The inspect dict of a run with no data: every key, no values."""
    from drho_world.recording.metrics import RunMetrics

    return RunMetrics().result()


def make_row(
    spec: RunSpec,
    status: int,
    report: Report | None,
    record: str | None = None,
    error: str | None = None,
) -> dict:
    """One run's row: the spec, the launcher's status, every inspect key, the bound and ratio."""
    rep = dict(report) if report is not None else _empty_report()
    rep.pop("scenario", None)  # the recorded name (``free-6-s2``) is ``name`` here
    row = {
        "scenario": spec.scenario,
        "label": spec.row_label,
        "seed": spec.seed,
        "random": spec.random,
        "name": spec.name,
        "status": int(status),
        "record": record,
        "variant": {
            "impair": list(spec.impair),
            "lockstep": spec.lockstep,
            "rtf": spec.rtf,
            "cpus": list(spec.cpus) if spec.cpus is not None else None,
            "fault": spec.fault.describe() if spec.fault is not None else None,
        },
    }
    if error:
        row["error"] = error
    row.update(rep)
    expected = list(spec.expected_deaths)
    row["expected_deaths"] = expected
    row["inspect_success"] = rep.get("success")
    row["ran_as_intended"] = ran_as_intended(row["status"], report, expected)
    if expected:
        row["success"] = survivors_succeeded(row, expected)
        row["makespan_s"] = _survivors_makespan(row, expected)
    row["lower_bound_s"] = spec.lower_bound_s
    row["makespan_ratio"] = makespan_ratio(row.get("makespan_s"), spec.lower_bound_s)
    row["stalled"] = rep.get("stalled")
    return row


def _survivors_makespan(row: dict, expected_deaths) -> float | None:
    """The last surviving robot's time to its goal (None unless every survivor reached)."""
    per_robot = row.get("per_robot") or {}
    times = [p.get("time_to_goal_s") for n, p in per_robot.items() if n not in expected_deaths]
    if not times or any(t is None for t in times):
        return None
    return max(times)


def ran_as_intended(status: int, report: Report | None, expected_deaths) -> bool:
    """Whether a run ran (and did not crash): the launcher's status 0 or 1 with no death
    expected; with expected deaths, status 3 with exactly those agents dead and nothing else."""
    expected = set(expected_deaths)
    if not expected:
        return status in (EXIT_OK, EXIT_FAILED)
    if status != EXIT_CRASH or report is None:
        return False
    died = report.get("died") or []
    return all(d.get("role") == "agent" for d in died) and {d.get("name") for d in died} == expected


def survivors_succeeded(row: dict, expected_deaths) -> bool:
    """A row with expected deaths succeeds when it ran as intended, every robot whose agent
    lived reached its goal, and nothing touched (the killed robot brakes where it is: a survivor
    that hits it is a contact)."""
    if not row.get("ran_as_intended"):
        return False
    coll = _collisions(row)
    per_robot = row.get("per_robot") or {}
    survivors = [n for n in per_robot if n not in set(expected_deaths)]
    return (
        coll == 0 and bool(survivors) and all(bool(per_robot[n].get("reached")) for n in survivors)
    )


class BenchInterrupted(Exception):
    """The bench was stopped (SIGINT/SIGTERM) before every run was done; ``rows`` has the
    finished ones."""

    def __init__(self, rows: list[dict]) -> None:
        super().__init__(f"interrupted after {len(rows)} runs")
        self.rows = rows


def run_until_signal(
    specs: list[RunSpec], runner: Runner, progress: Progress | None = None
) -> tuple[list[dict], bool]:
    """``run_bench`` with SIGINT/SIGTERM ending it cleanly (the launcher stops its fleet on the
    KeyboardInterrupt): ``(rows done, whether it was interrupted)``."""
    import signal

    stop = threading.Event()

    def on_signal(signum, frame) -> None:
        stop.set()
        raise KeyboardInterrupt

    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
    try:
        return run_bench(specs, runner, progress, stop), False
    except BenchInterrupted as exc:
        return exc.rows, True
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def run_bench(
    specs: list[RunSpec],
    runner: Runner,
    progress: Progress | None = None,
    stop: threading.Event | None = None,
) -> list[dict]:
    """Run every spec through ``runner`` in order; rows in the same order. A runner that raises
    is a crashed run (status 3, the error kept in the row); the bench goes on. ``stop`` set (or
    a KeyboardInterrupt) ends it with ``BenchInterrupted``; the run it cut short is dropped."""
    rows: list[dict] = []
    try:
        for spec in specs:
            if stop is not None and stop.is_set():
                raise BenchInterrupted(rows)
            if progress is not None:
                progress.begin(spec)
            try:
                status, report = runner(spec)
                row = make_row(spec, status, report, getattr(runner, "last_record", None))
            except KeyboardInterrupt:
                raise BenchInterrupted(rows) from None
            except Exception as exc:  # a broken run must not lose the others' results
                row = make_row(
                    spec,
                    EXIT_CRASH,
                    None,
                    getattr(runner, "last_record", None),
                    error=f"{type(exc).__name__}: {exc}",
                )
            if stop is not None and stop.is_set():
                raise BenchInterrupted(rows)  # this run was cut short: not a result
            rows.append(row)
            if progress is not None:
                progress.end(row)
    finally:
        if progress is not None:
            progress.close()
    return rows


def exit_status(rows: list[dict]) -> int:
    """0 when every run ran (even if some failed: the table says so), 3 if one crashed."""
    return EXIT_CRASH if any(_crashed(r) for r in rows) else EXIT_OK


def _crashed(row: dict) -> bool:
    # 2 cannot happen for a planned (validated) run unless something is broken: a crash too;
    # 3 is no crash when exactly the expected agents died (a kill row).
    if "ran_as_intended" in row:
        return not row["ran_as_intended"]
    return row["status"] not in (EXIT_OK, EXIT_FAILED)


# ---------------------------------------------------------------------------------------------
# Aggregation and text


def _collisions(row: dict) -> int | None:
    c = row.get("collisions")
    if not c:
        return None
    return int(c.get("robot_robot", 0)) + int(c.get("robot_obstacle", 0))


def _get(row: dict, *path):
    x = row
    for k in path:
        if not isinstance(x, dict):
            return None
        x = x.get(k)
    return x


def _mean(xs) -> float | None:
    xs = [float(x) for x in xs if x is not None]
    return sum(xs) / len(xs) if xs else None


def _summary(label: str, rows: list[dict]) -> dict:
    coll = [_collisions(r) for r in rows]
    clear = [r.get("min_clearance_m") for r in rows if r.get("min_clearance_m") is not None]
    fb = [_get(r, "plan", "feedback_ms", "p95") for r in rows]
    fb = [x for x in fb if x is not None]
    lat = [_get(r, "latency_ms", "p95") for r in rows]
    lat = [x for x in lat if x is not None]
    robot_hz = [
        p.get("rate_hz")
        for r in rows
        for p in (r.get("per_robot") or {}).values()
        if isinstance(p, dict) and p.get("rate_hz") is not None
    ]
    stalled = [len(r["stalled"]) for r in rows if r.get("stalled") is not None]
    timed = [r for r in rows if r.get("makespan_s") is not None]
    return {
        "scenario": label,
        "runs": len(rows),
        "success": sum(bool(r.get("success")) for r in rows),
        "crashed": sum(_crashed(r) for r in rows),
        "success_rate": (sum(bool(r.get("success")) for r in rows) / len(rows)) if rows else None,
        "collisions": sum(c for c in coll if c is not None)
        if any(c is not None for c in coll)
        else None,
        "min_clearance_m": min(clear) if clear else None,
        "makespan_s": _mean(r.get("makespan_s") for r in rows),
        # Over the runs with a makespan (if any), so that makespan / bound ~ ratio in the table.
        "lower_bound_s": _mean(r.get("lower_bound_s") for r in (timed or rows)),
        "makespan_ratio": _mean(r.get("makespan_ratio") for r in rows),
        "makespan_ratio_max": max(
            (r["makespan_ratio"] for r in rows if r.get("makespan_ratio") is not None), default=None
        ),
        "path_length_ratio": _mean(r.get("path_length_ratio") for r in rows),
        "plan_rate_hz": _mean(_get(r, "plan", "rate_hz") for r in rows),
        # The slowest robot's plan rate over every run (a frozen or starved agent shows here).
        "plan_rate_hz_min": min(robot_hz) if robot_hz else None,
        "feedback_ms_p95": max(fb) if fb else None,
        "latency_ms_p95": max(lat) if lat else None,
        "stalled": sum(stalled) if stalled else None,
        # The launcher's real-time factor while running: how much sim time a wall-clock
        # impairment delay or freeze spans (lockstep on a small machine runs below 1).
        "rtf": _mean(r.get("rtf") for r in rows),
    }


def aggregate(rows: list[dict]) -> list[dict]:
    """One summary per row label (the scenario for a plain run; in first-run order) and a last
    one, ``all``, over every run.

    Means over the runs that have the figure (makespan only exists when all robots reached);
    min clearance is the minimum, feedback p95 the worst run's, collisions and stalled robots
    are totals.
    """
    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(r.get("label") or r["scenario"], []).append(r)
    out = [_summary(name, rs) for name, rs in groups.items()]
    if len(groups) > 1:
        out.append(_summary("all", rows))
    return out


def number_cell(x, digits: int = 2) -> str:
    """A table cell: ``x`` to ``digits`` decimals, an int as it is, ``-`` for none or non-finite."""
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{digits}f}" if math.isfinite(x) else "-"
    return str(x)


TABLE_COLUMNS = (
    "scenario",
    "runs",
    "success",
    "coll",
    "min clr m",
    "makespan s",
    "LB s",
    "ratio",
    "path",
    "plan Hz",
    "Hz min",
    "fb p95 ms",
    "lat p95 ms",
    "rtf",
    "stalled",
)


def format_table(summaries: list[dict]) -> str:
    """The bench table: one line per scenario (and ``all``)."""
    lines = [TABLE_COLUMNS]
    for s in summaries:
        rate = s["success_rate"]
        success = f"{s['success']}/{s['runs']}" + (
            f" {100 * rate:.0f}%" if rate is not None else ""
        )
        if s["crashed"]:
            success += f" ({s['crashed']} crashed)"
        lines.append(
            (
                s["scenario"],
                str(s["runs"]),
                success,
                number_cell(s["collisions"]),
                number_cell(s["min_clearance_m"], 3),
                number_cell(s["makespan_s"], 1),
                number_cell(s["lower_bound_s"], 1),
                number_cell(s["makespan_ratio"], 2),
                number_cell(s["path_length_ratio"], 2),
                number_cell(s["plan_rate_hz"], 1),
                number_cell(s["plan_rate_hz_min"], 1),
                number_cell(s["feedback_ms_p95"], 1),
                number_cell(s["latency_ms_p95"], 1),
                number_cell(s["rtf"], 2),
                number_cell(s["stalled"]),
            )
        )
    widths = [max(len(row[i]) for row in lines) for i in range(len(TABLE_COLUMNS))]
    text = []
    for k, row in enumerate(lines):
        if k == len(lines) - 1 and k > 1 and summaries[-1]["scenario"] == "all":
            text.append("  ".join("-" * w for w in widths))
        text.append(
            "  ".join(
                c.ljust(widths[i]) if i == 0 else c.rjust(widths[i]) for i, c in enumerate(row)
            ).rstrip()
        )
    return "\n".join(text)


def bench_json(rows: list[dict]) -> dict:
    """``{"machine", "commit", "runs": [row, ...], "summary": [per scenario, ..., all]}``."""
    from protocol.provenance import commit, machine

    return {"machine": machine(), "commit": commit(), "runs": rows, "summary": aggregate(rows)}


# ---------------------------------------------------------------------------------------------
# Progress on stderr


class Progress:
    """``bench [3/12] 25%  circle-16  elapsed 0:02:13``: redrawn in place every second on a
    terminal (a thread ticks the clock), one line per run start and end otherwise."""

    def __init__(
        self,
        total: int,
        stream=None,
        tty: bool | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.total = total
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.clock = clock
        self.t0 = clock()
        self.done = 0
        self.current: RunSpec | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if self.tty:
            self._thread = threading.Thread(target=self._tick, name="bench-progress", daemon=True)
            self._thread.start()

    def _elapsed(self) -> str:
        s = int(self.clock() - self.t0)
        return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"

    def line(self) -> str:
        pct = 100 * self.done / self.total if self.total else 100.0
        cur = ""
        if self.current is not None:
            c = self.current
            cur = f"  {c.label or c.name} ({c.robots} robots)"
        return f"bench [{self.done}/{self.total}] {pct:3.0f}%{cur}  elapsed {self._elapsed()}"

    def _write(self, text: str, final: bool = False) -> None:
        with self._lock:
            if self.tty:
                self.stream.write("\r\x1b[K" + text + ("\n" if final else ""))
            else:
                self.stream.write(text + "\n")
            self.stream.flush()

    def _tick(self) -> None:
        while not self._stop.wait(1.0):
            if self.current is not None:
                self._write(self.line())

    def begin(self, spec: RunSpec) -> None:
        self.current = spec
        self._write(self.line())

    def end(self, row: dict) -> None:
        self.done += 1
        spec, self.current = self.current, None
        if _crashed(row):
            what = "crashed"
        elif row.get("expected_deaths"):
            killed = ", ".join(row["expected_deaths"])
            what = ("ok" if row.get("success") else "failed") + f" ({killed} killed as planned)"
        else:
            what = {EXIT_OK: "ok", EXIT_FAILED: "failed"}[row["status"]]
        name = (spec.label or spec.name) if spec is not None else row.get("label", row.get("name"))
        self._write(
            f"bench [{self.done}/{self.total}] {name}: {what}  elapsed {self._elapsed()}",
            final=True,
        )

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)


# ---------------------------------------------------------------------------------------------
# The real runner


class LauncherRunner:
    """Runs a spec as a fleet through ``drho_world.launcher``: lockstep, as fast as the machine
    allows (unless the spec says otherwise: impair specs to every agent, real time, CPUs, a
    fault), one namespace per run, the recording and logs under ``out_dir``.

    The run's name carries its seed (``free-6-s2``), so the world and every agent build the same
    random layout from the name alone; ``seed`` also goes to the launcher (the world's noise).
    The launcher's own lines (and the summary it prints) go to ``<run>.launch.txt``.
    """

    def __init__(
        self, out_dir: str | Path, planner_config: str | None = None, start_timeout_s: float = 60.0
    ) -> None:
        self.out_dir = Path(out_dir)
        self.planner_config = planner_config
        self.start_timeout_s = start_timeout_s
        self.last_record: str | None = None
        self._tag = f"bench-{os.getpid()}"

    def paths(self, spec: RunSpec) -> tuple[Path, Path, Path]:
        stem = f"{spec.index:03d}-{spec.name}"
        return (
            self.out_dir / f"{stem}.mcap",
            self.out_dir / f"{stem}.logs",
            self.out_dir / f"{stem}.launch.txt",
        )

    def options(self, spec: RunSpec, record: Path, log_dir: Path):
        """The ``LaunchOptions`` of one run."""
        from drho_world.launcher import LaunchOptions

        return LaunchOptions(
            scenario=spec.name,
            record=str(record),
            namespace=f"{self._tag}-{spec.index}",
            lockstep=spec.lockstep,
            rtf=spec.rtf,
            seed=spec.seed,
            quiet=True,
            log_dir=str(log_dir),
            planner_config=self.planner_config,
            start_timeout_s=self.start_timeout_s,
            # As `drho-world launch --impair` hands them on (protocol.impair.impair_argv).
            extra_agent_args=[a for text in spec.impair for a in ("--impair", text)],
            cpus=spec.cpus,
            faults=[spec.fault] if spec.fault is not None else [],
        )

    def launcher(self, opts, out):
        from drho_world.launcher import Launcher

        return Launcher(opts, out=out)

    def finish(self, launcher, report: Report | None, record: Path) -> Report | None:
        """The report of a finished run (a subclass may add to it)."""
        return report

    def __call__(self, spec: RunSpec) -> tuple[int, Report | None]:
        record, log_dir, launch_log = self.paths(spec)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.last_record = str(record)
        opts = self.options(spec, record, log_dir)
        with launch_log.open("w") as out, contextlib.redirect_stdout(out):
            launcher = self.launcher(opts, out)
            status = launcher.run()
        return status, self.finish(launcher, getattr(launcher, "report", None), record)
