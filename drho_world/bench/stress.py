"""The stress bench: ``random-mixed-<seed>`` for N seeds, each a fleet run as ``drho-world bench``
runs its suites (``fleet.plan_runs``, ``fleet.run_until_signal``, a ``fleet.LauncherRunner``).

Per seed (a *stress row*, built by ``stress_row`` from the fleet row and the scene): robots and
their models, obstacles, success, robots reached, contacts (robot-robot plus robot-obstacle
collision episodes), minimum clearance (m, negative: overlap), the makespan and its ratio to the
straight-line bound of the slowest robot (``suites.lower_bound_s``), each arrived robot's own
ratio (its time to goal over its own straight-line bound, ``suites.robot_lower_bound_s``; the
worst and the mean), and for every robot that did not arrive its name, model, last planner mode
(Diag ``mode`` of its last cycle where the message has one, else its ``fallback``) and last
position (``world/truth``), with its distance to its goal. The summary over seeds: the share of
robots arriving, total contacts, the worst clearance, the makespan ratios.

The pure part (plan, rows, summary, table, JSON) takes dicts; ``StressRunner`` adds to each
run's report the last state of every robot, read from the recording (only the last message of
each key is decoded). Lengths m, times s of sim time unless named otherwise.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from drho_world.bench.fleet import (
    BenchError,
    LauncherRunner,
    Report,
    RunSpec,
    number_cell,
    plan_runs,
)
from drho_world.bench.suites import STRESS_FAMILY, robot_lower_bound_s, stress_names
from protocol.scenario import MIXED_ROBOTS, Scenario, ScenarioError, load_scenario

# ---------------------------------------------------------------------------------------------
# Planning


def scene_facts(scenario: Scenario) -> dict:
    """What a stress row needs of its scene: ``obstacles`` (count), ``models`` (robots per
    model) and per robot its ``model``, straight-line bound ``lower_bound_s`` and ``goal_m``."""
    models: dict[str, int] = {}
    robots = {}
    for r in scenario.robots:
        models[r.model.name] = models.get(r.model.name, 0) + 1
        robots[r.name] = {
            "model": r.model.name,
            "lower_bound_s": round(robot_lower_bound_s(r), 4),
            "goal_m": [round(float(x), 4) for x in r.final_goal],
        }
    return {
        "obstacles": len(scenario.obstacles),
        "models": dict(sorted(models.items())),
        "robots": robots,
    }


def plan_stress_runs(
    seeds: int,
    first_seed: int = 0,
    robots: int | None = None,
    duration_s: float | None = None,
) -> tuple[list[RunSpec], dict[str, dict]]:
    """The runs of seeds ``first_seed .. first_seed + seeds - 1`` (``robots``: force that many
    robots, ``random-mixed-<seed>-n<robots>``; ``duration_s``: cap each run, sim s) and the
    facts of each scene by run name (``scene_facts``). Raises ``BenchError`` on bad arguments."""
    for flag, value, low in (("--seeds", seeds, 1), ("--first-seed", first_seed, 0)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise BenchError(f"{flag}: expected an integer >= {low}, got {value!r}")
    lo, hi = MIXED_ROBOTS
    if robots is not None and (
        isinstance(robots, bool) or not isinstance(robots, int) or not lo <= robots <= hi
    ):
        raise BenchError(f"--robots: expected an integer from {lo} to {hi}, got {robots!r}")
    if duration_s is not None and not (
        isinstance(duration_s, (int, float)) and math.isfinite(duration_s) and duration_s > 0
    ):
        raise BenchError(f"--duration: expected a number of sim s > 0, got {duration_s!r}")
    names = stress_names(seeds, first_seed, robots)
    specs = plan_runs(names, 1)
    facts = {}
    for i, spec in enumerate(specs):
        try:
            facts[spec.name] = scene_facts(load_scenario(spec.name))
        except ScenarioError as exc:  # plan_runs loaded it already: not expected
            raise BenchError(str(exc)) from None
        if duration_s is not None and duration_s < spec.duration_s:
            specs[i] = dataclasses.replace(spec, duration_s=float(duration_s))
    return specs, facts


# ---------------------------------------------------------------------------------------------
# Rows and summary (pure)


def _contacts(row: dict) -> int | None:
    c = row.get("collisions")
    if not c:
        return None
    return int(c.get("robot_robot", 0)) + int(c.get("robot_obstacle", 0))


def _last_of(row: dict, name: str) -> dict:
    """A robot's last mode and position: the recording's (``last_state``), else inspect's own
    per-robot ``last_mode`` / ``last_position_m`` where it has them."""
    last = dict((row.get("last_state") or {}).get(name) or {})
    per = (row.get("per_robot") or {}).get(name) or {}
    if last.get("mode") is None and per.get("last_mode") is not None:
        last["mode"] = per["last_mode"]
    if last.get("position_m") is None and per.get("last_position_m") is not None:
        last["position_m"] = list(per["last_position_m"])
    return last


def stress_row(row: dict, facts: dict) -> dict:
    """One seed's stress row from its fleet row (``fleet.make_row``'s, with ``last_state`` from
    ``StressRunner``) and its scene's ``scene_facts``."""
    per_robot = row.get("per_robot") or {}
    ratios = []
    not_arrived = []
    for name, info in facts["robots"].items():
        p = per_robot.get(name) or {}
        ttg, bound = p.get("time_to_goal_s"), info["lower_bound_s"]
        if p.get("reached") and ttg is not None and bound > 1e-9:
            ratios.append(float(ttg) / bound)
        if p.get("reached"):
            continue
        last = _last_of(row, name)
        pos = last.get("position_m")
        dist = None
        if pos is not None:
            dist = round(math.hypot(pos[0] - info["goal_m"][0], pos[1] - info["goal_m"][1]), 3)
        not_arrived.append(
            {
                "name": name,
                "model": info["model"],
                "mode": last.get("mode"),
                "fallback": last.get("fallback"),
                "position_m": pos,
                "goal_m": info["goal_m"],
                "distance_to_goal_m": dist,
            }
        )
    robots = len(facts["robots"])
    reached = row.get("reached")
    ran = bool(row.get("ran_as_intended"))
    if not ran:  # a crash (agents that never came up, say) says nothing of the planner
        not_arrived = []
    return {
        "seed": row.get("seed"),
        "name": row.get("name"),
        "robots": robots,
        "models": facts["models"],
        "obstacles": facts["obstacles"],
        "status": row.get("status"),
        "ran_as_intended": ran,
        "success": bool(row.get("success")),
        "reached": reached if reached is not None else (robots - len(not_arrived) if ran else 0),
        "contacts": _contacts(row),
        "collisions": row.get("collisions"),
        "min_clearance_m": row.get("min_clearance_m"),
        "makespan_s": row.get("makespan_s"),
        "lower_bound_s": row.get("lower_bound_s"),
        "makespan_ratio": row.get("makespan_ratio"),
        "robot_ratio_max": round(max(ratios), 4) if ratios else None,
        "robot_ratio_mean": round(sum(ratios) / len(ratios), 4) if ratios else None,
        "duration_s": row.get("duration_s"),
        "rtf": row.get("rtf"),
        "wall_s": row.get("wall_s"),
        "record": row.get("record"),
        "error": row.get("error"),
        "not_arrived": not_arrived,
    }


def stress_summary(rows: list[dict]) -> dict:
    """Over the seeds: runs, successes, crashes (``crashed_seeds``), and over the seeds that ran
    (no crash): robots and how many arrived (and the %), total contacts, the worst clearance,
    the mean and worst makespan ratio."""
    ran = [r for r in rows if r["ran_as_intended"]]
    robots = sum(r["robots"] for r in ran)
    arrived = sum(r["reached"] or 0 for r in ran)
    contacts = [r["contacts"] for r in ran if r["contacts"] is not None]
    clear = [r["min_clearance_m"] for r in ran if r["min_clearance_m"] is not None]
    ratio = [r["makespan_ratio"] for r in ran if r["makespan_ratio"] is not None]
    return {
        "seeds": len(rows),
        "success": sum(r["success"] for r in rows),
        "crashed": len(rows) - len(ran),
        "crashed_seeds": [r["seed"] for r in rows if not r["ran_as_intended"]],
        "robots": robots,
        "arrived": arrived,
        "arrived_pct": round(100.0 * arrived / robots, 2) if robots else None,
        "contacts": sum(contacts) if contacts else None,
        "min_clearance_m": min(clear) if clear else None,
        "makespan_ratio_mean": round(sum(ratio) / len(ratio), 4) if ratio else None,
        "makespan_ratio_max": max(ratio) if ratio else None,
        "not_arrived": sum(len(r["not_arrived"]) for r in rows),
    }


def stress_json(
    fleet_rows: list[dict],
    facts: dict[str, dict],
    first_seed: int,
    seeds: int,
    robots: int | None = None,
    duration_s: float | None = None,
) -> dict:
    """``{"bench": "stress", "machine", "commit", "family", "first_seed", "seeds", "robots",
    "duration_s", "rows": [stress row per seed], "summary", "runs": [fleet row per seed]}``."""
    from protocol.provenance import commit, machine

    rows = [stress_row(r, facts[r["name"]]) for r in fleet_rows if r.get("name") in facts]
    return {
        "bench": "stress",
        "machine": machine(),
        "commit": commit(),
        "family": STRESS_FAMILY,
        "first_seed": first_seed,
        "seeds": seeds,
        "robots": robots,
        "duration_s": duration_s,
        "rows": rows,
        "summary": stress_summary(rows),
        "runs": fleet_rows,
    }


# ---------------------------------------------------------------------------------------------
# Text

TABLE_COLUMNS = (
    "seed",
    "robots",
    "obs",
    "success",
    "reached",
    "contacts",
    "min clr m",
    "makespan s",
    "LB s",
    "ratio",
    "robot ratio max",
)


def row_cells(r: dict) -> tuple[str, ...]:
    """A stress row's cells, in TABLE_COLUMNS order."""
    ok = "yes" if r["success"] else ("crashed" if not r["ran_as_intended"] else "no")
    return (
        str(r["seed"]),
        str(r["robots"]),
        str(r["obstacles"]),
        ok,
        f"{r['reached']}/{r['robots']}",
        number_cell(r["contacts"]),
        number_cell(r["min_clearance_m"], 3),
        number_cell(r["makespan_s"], 1),
        number_cell(r["lower_bound_s"], 1),
        number_cell(r["makespan_ratio"], 2),
        number_cell(r["robot_ratio_max"], 2),
    )


def stuck_line(r: dict, s: dict) -> str:
    """``seed 3: neo7 (neo) last mode yielding at (1.20, -0.40), 2.85 m from its goal``."""
    pos = s.get("position_m")
    where = f"at ({pos[0]:.2f}, {pos[1]:.2f})" if pos is not None else "at an unknown position"
    far = s.get("distance_to_goal_m")
    mode = s.get("mode") or "unknown"
    return f"seed {r['seed']}: {s['name']} ({s['model']}) last mode {mode} {where}" + (
        f", {far:.2f} m from its goal" if far is not None else ""
    )


def crash_line(r: dict, logs: bool = True) -> str:
    """``seed 0: random-mixed-0 did not run as intended (launcher status 3); its logs beside
    <record>`` (``logs`` False: without the path)."""
    why = r.get("error") or f"launcher status {r.get('status')}"
    where = f"; its logs beside {r['record']}" if logs and r.get("record") else ""
    return f"seed {r['seed']}: {r['name']} did not run as intended ({why}){where}"


def summary_line(s: dict) -> str:
    pct = "-" if s["arrived_pct"] is None else f"{s['arrived_pct']:.1f}%"
    crashed = s["crashed"]
    ran = f" in the {s['seeds'] - crashed} that ran" if crashed else ""
    return (
        f"{s['seeds']} seeds: {s['success']} succeeded"
        + (
            f", {crashed} crashed (seeds {', '.join(map(str, s['crashed_seeds']))})"
            if crashed
            else ""
        )
        + f"; {s['arrived']}/{s['robots']} robots arrived{ran} ({pct}); contacts "
        f"{number_cell(s['contacts'])}; worst clearance {number_cell(s['min_clearance_m'], 3)} m"
        f"; makespan ratio mean {number_cell(s['makespan_ratio_mean'], 2)}, worst "
        f"{number_cell(s['makespan_ratio_max'], 2)}"
    )


def format_table(doc: dict) -> str:
    """The stress bench's text: one line per seed, the robots that did not arrive, the summary."""
    lines = [TABLE_COLUMNS, *(row_cells(r) for r in doc["rows"])]
    widths = [max(len(row[i]) for row in lines) for i in range(len(TABLE_COLUMNS))]
    text = ["  ".join(c.rjust(widths[i]) for i, c in enumerate(row)).rstrip() for row in lines]
    stuck = [stuck_line(r, s) for r in doc["rows"] for s in r["not_arrived"]]
    if stuck:
        text += ["", "not arrived:", *(f"  {line}" for line in stuck)]
    crashed = [crash_line(r) for r in doc["rows"] if not r["ran_as_intended"]]
    if crashed:
        text += ["", "crashed:", *(f"  {line}" for line in crashed)]
    text += ["", summary_line(doc["summary"])]
    return "\n".join(text)


# ---------------------------------------------------------------------------------------------
# The runner


def last_states(record: str | Path) -> dict[str, dict]:
    """Each robot's last state in a recording: ``mode`` (its last Diag's ``mode`` where the
    message has one, else its ``fallback``), ``fallback``, ``position_m`` (the last
    ``world/truth``) and ``stamp_s``. Only the last message of each key is decoded."""
    from drho_world.recording.mcap_io import RunFile

    def wanted(key: str) -> bool:
        return key == "world/truth" or (key.startswith("robot/") and key.endswith("/diag"))

    last = {}
    for m in RunFile(record).messages(wanted):
        last[m.key] = m
    out: dict[str, dict] = {}
    truth = last.pop("world/truth", None)
    if truth is not None:
        t = truth.decode()
        for name, p in zip(t.names, t.p, strict=False):
            out[str(name)] = {
                "position_m": [round(float(p[0]), 3), round(float(p[1]), 3)],
                "stamp_s": float(t.stamp),
            }
    for key, m in last.items():
        name = key.split("/")[1]
        d = m.decode()
        mode = getattr(d, "mode", None)
        entry = out.setdefault(name, {})
        entry["fallback"] = d.fallback
        entry["mode"] = mode if mode is not None else d.fallback
    return out


class StressRunner(LauncherRunner):
    """``fleet.LauncherRunner`` that caps each run at its spec's ``duration_s`` and adds
    ``last_state`` (``last_states`` of the recording) to its report."""

    def options(self, spec: RunSpec, record: Path, log_dir: Path):
        return dataclasses.replace(
            super().options(spec, record, log_dir), duration_s=spec.duration_s
        )

    def finish(self, launcher, report: Report | None, record: Path) -> Report | None:
        if report is None:
            return None
        out = dict(report)
        try:
            out["last_state"] = last_states(record)
        except Exception as exc:  # a broken recording must not lose the run's metrics
            out["last_state"] = None
            out["last_state_error"] = f"{type(exc).__name__}: {exc}"
        return out
