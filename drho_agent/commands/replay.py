"""``drho-agent replay RUN.mcap --robot NAME``: re-run one robot's planner on its recording."""

from __future__ import annotations

import json
import math
import sys

from drho_agent.commands import HelpFormatter

# Replayed plans closer than this to the recorded ones count as the same (m): PIQP is
# deterministic, so a replay of the same code and config on the same inputs matches exactly;
# this leaves room only for float summation order across numpy builds.
SAME_M = 1e-6


def register(sub) -> None:
    p = sub.add_parser(
        "replay",
        help="re-run one robot's planner on what it heard in a recording",
        formatter_class=HelpFormatter,
        description=(
            "Feed one robot's recorded inputs (its odometry, scans and goals, and the fleet/state "
            "messages it took) through the same perception, tracking and planning code, cycle by "
            "cycle, in the order the agent's two threads ran them (its diag and prep records say "
            "which), and compare each replayed plan with the one the robot published: the largest "
            "distance between the two over the horizon. On a recording of the same code and "
            "planner config the replay reproduces the plans (differences under 1 micrometre); "
            "with --planner-config it shows what the robot would have done with other "
            "parameters. Exit status: 0 reproduced (or replayed with another config), 1 some plan "
            "differs, 2 a bad file, robot or flag."
        ),
    )
    p.add_argument("recording", metavar="RUN.mcap", help="a run recorded by drho-world launch")
    p.add_argument("--robot", required=True, metavar="NAME", help="the robot to replay")
    p.add_argument(
        "--scenario",
        default=None,
        help="built-in name or TOML file the robot is described in (default: the one the "
        "recording's world/map names)",
    )
    p.add_argument("--seed", type=int, default=None, help="layout seed of a random scenario")
    p.add_argument(
        "--planner-config",
        default=None,
        metavar="FILE",
        help="TOML file of planner parameter overrides (the one the run was launched with, to "
        "reproduce it; another, to ask what would have happened)",
    )
    p.add_argument(
        "--perception",
        choices=("paper", "lsq"),
        default=None,
        help="obstacle shape method, as given to the agent (default: the module's default)",
    )
    p.add_argument(
        "--from",
        dest="t_from",
        type=float,
        default=None,
        metavar="T",
        help="compare cycles from sim time T (s) on (earlier ones are replayed too)",
    )
    p.add_argument(
        "--to",
        dest="t_to",
        type=float,
        default=None,
        metavar="T",
        help="stop after the cycle at sim time T (s)",
    )
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument(
        "--record",
        default=None,
        metavar="OUT.mcap",
        help="write the replayed plans, diags and regions to this MCAP file, under the "
        "namespace <recorded namespace>-replay",
    )
    p.set_defaults(func=run)


def read_inputs(path: str, name: str):
    """``(ReplayInputs, Map or None, namespace, messages rejected)`` of robot ``name``."""
    import zlib

    from drho_agent.replay import ReplayInputs
    from protocol import ProtocolError
    from protocol.runfile import RunFile

    run = RunFile(path)
    base = f"robot/{name}/"
    leaves = {"odom", "scan", "diag", "prep", "traj", "goal", "goal_ack"}
    want = {base + leaf for leaf in leaves} | {"fleet/state", "world/map"}
    got: dict[str, list] = {leaf: [] for leaf in leaves}
    states = {}
    world_map = None
    namespace = None
    rejected = 0
    for m in run.messages(want):
        if namespace is None:
            namespace = m.topic.split("/")[1]
        try:
            msg = m.decode()
        except ProtocolError:
            rejected += 1
            continue
        if m.key == "fleet/state":
            states[zlib.crc32(m.data)] = msg
        elif m.key == "world/map":
            world_map = world_map or msg
        else:
            got[m.key[len(base) :]].append(msg)
    inputs = ReplayInputs(
        odoms=got["odom"],
        scans=got["scan"],
        diags=got["diag"],
        preps=got["prep"],
        trajs=got["traj"],
        states=states,
        goals=got["goal"],
        acks=got["goal_ack"],
    )
    return inputs, world_map, namespace or "default", rejected, run.truncated


def run(args) -> int:
    from drho_agent.planning.config import ConfigError, planner_config_for
    from drho_agent.replay import Replay, ReplayError, summary
    from protocol.runfile import RecordingError
    from protocol.scenario import ScenarioError, load_scenario

    prog = "drho-agent replay"
    try:
        inputs, world_map, namespace, rejected, truncated = read_inputs(args.recording, args.robot)
    except RecordingError as exc:
        print(f"{prog}: {args.recording}: {exc}", file=sys.stderr)
        return 2
    if truncated:
        print(f"{prog}: {args.recording}: {truncated}; replaying what is there", file=sys.stderr)
    scenario_name = args.scenario or (world_map.scenario if world_map else None)
    if scenario_name is None:
        print(f"{prog}: the recording has no world/map: give --scenario", file=sys.stderr)
        return 2
    try:
        scenario = load_scenario(scenario_name, seed=args.seed)
        robot = scenario.robot(args.robot)
        cfg = planner_config_for(robot, args.planner_config)
    except (ScenarioError, ConfigError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    except KeyError:
        print(
            f"{prog}: --robot: no robot named {args.robot!r} in {scenario_name!r}", file=sys.stderr
        )
        return 2
    try:
        replay = Replay(robot, cfg, inputs, args.perception)
    except ReplayError as exc:
        print(f"{prog}: {args.recording}: {exc}", file=sys.stderr)
        return 2
    writer = _ReplayWriter(args.record, f"{namespace}-replay", args.robot) if args.record else None
    try:
        diffs = replay.run(
            -math.inf if args.t_from is None else args.t_from,
            math.inf if args.t_to is None else args.t_to,
            on_cycle=writer.write if writer else None,
        )
    finally:
        if writer:
            writer.close()
    out = summary(args.robot, diffs, len(inputs.diags))
    out["config_matches_recording"] = replay.config_matches
    out["missing_states"] = sum(d.missing_states for d in diffs)
    out["missing_scans"] = replay.missing_scans
    out["scans_mapped"] = replay.scans_mapped
    out["rejected_messages"] = rejected
    same = out["max_position_diff_m"] is None or out["max_position_diff_m"] <= SAME_M
    if args.json:
        print(json.dumps(out))
    else:
        _print_text(out, same)
    return 0 if same or not replay.config_matches else 1


def _print_text(out: dict, same: bool) -> None:
    diffs = [c["diff_m"] for c in out["per_cycle"] if c["diff_m"] is not None]
    worst = max(out["per_cycle"], key=lambda c: c["diff_m"] or 0.0, default=None)
    print(f"robot             {out['robot']}")
    print(f"cycles            {out['cycles']} recorded, {out['compared']} compared")
    print(f"scans mapped      {out['scans_mapped']}")
    if diffs:
        over = sum(d > SAME_M for d in diffs)
        print(
            f"max plan diff     {max(diffs):.3g} m (cycle {worst['cycle']}, t {worst['stamp']} s)"
        )
        print(f"cycles differing  {over} (> {SAME_M:g} m)")
    if not out["config_matches_recording"]:
        print("planner config    differs from the recorded agent's")
    if out["missing_states"] or out["missing_scans"]:
        print(
            f"missing inputs    {out['missing_states']} states, {out['missing_scans']} scans "
            "(the recorder did not get them)"
        )
    if out["config_matches_recording"]:
        print("result            " + ("reproduced" if same else "differs"))


class _ReplayWriter:
    """Writes each replayed plan, diag and regions to an MCAP file in drho's recording format
    (the regions on their own key, after the diag, as the agent publishes them)."""

    def __init__(self, path: str, namespace: str, robot: str) -> None:
        from mcap.writer import Writer

        from protocol import Keys

        self._f = open(path, "wb")  # noqa: SIM115 - closed in close()
        self._w = Writer(self._f)
        self._w.start(profile="", library="drho-agent replay")
        keys = Keys(namespace)
        self._channels = {}
        schema = self._w.register_schema(name="drho", encoding="", data=b"")
        for leaf in ("traj", "diag", "regions"):
            topic = keys.robot(robot, leaf)
            self._channels[leaf] = self._w.register_channel(
                topic=topic, message_encoding="msgpack", schema_id=schema
            )

    def write(self, diff, result) -> None:
        from drho_agent.core import region_fields
        from protocol import Diag, Regions, encode

        t_ns = int(round(diff.stamp * 1e9))
        self._put("traj", encode(result.traj), t_ns)
        diag = Diag(
            stamp=diff.stamp,
            feedback_ms=0.0,
            preparation_ms=0.0,
            solve_ms=float(result.timings_ms.get("solve", 0.0)),
            latency_ms=0.0,
            qp_status=int(result.status),
            iterations=int(result.iterations),
            fallback=result.fallback,
            tracks=0,
            obstacles=0,
            dropped=0,
            cycle=diff.cycle,
        )
        self._put("diag", encode(diag), t_ns)
        regions = Regions(stamp=diff.stamp, cycle=diff.cycle, **region_fields(result))
        self._put("regions", encode(regions), t_ns)

    def _put(self, leaf: str, data: bytes, t_ns: int) -> None:
        self._w.add_message(
            channel_id=self._channels[leaf], log_time=t_ns, publish_time=t_ns, data=data
        )

    def close(self) -> None:
        self._w.finish()
        self._f.close()
