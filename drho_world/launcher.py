"""``drho-world launch``: one world, one recorder and one agent process per robot, as a fleet.

Every process is a separate OS process joined through one Zenoh layout: the world listens on a
free loopback port (the hub); the recorder, the agents and the launcher's own monitoring session
connect to it in peer mode with gossip on, each listening on its own loopback port, so they find
each other through the hub and form a full mesh (a hub alone does not route between
peers). ``fleet/state`` therefore flows agent to agent directly.

Order: world (holds sim time at 0 until every agent's liveliness token is up), recorder (waited
for through its ``ready/recorder`` token so nothing is missed), agents. The run ends when the world
exits (every robot reached and held its final goal, or the duration). Then agents, then the
recorder are stopped; stragglers are killed. Children die with the launcher (PR_SET_PDEATHSIG), so
a killed launcher leaves no orphans.

Deaths while the fleet runs: a dead agent or recorder does not end the run. The world stops
waiting for an agent whose ``alive/<name>`` token is gone and brakes its robot once its last plan
is stale, so the survivors go on; the launcher then ends the run itself once every robot whose
agent lives has held its final goal for 1 s (the world's own end counts every robot). A dead
recorder leaves a file that reads to its last chunk. A dead world ends the run. Every death is
listed in the summary and makes the exit status 3.

Scheduled faults (``LaunchOptions.faults``, for the bench's robustness rows): once the monitor's sim
time passes a fault's ``at_sim_s`` the launcher itself SIGKILLs that robot's agent (a death like any
other, handled as above), or SIGSTOPs it and SIGCONTs it ``freeze_s`` wall seconds later.
``LaunchOptions.cpus`` pins every child to those CPUs (``sched_setaffinity``).
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from drho_world.procstat import ProcTrack
from protocol.process import die_with_parent

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_CRASH = 0, 1, 2, 3
# Sim s every robot whose agent lives must hold its final goal before the launcher ends a run that
# lost an agent: the world's --stop-when-reached hold, which counts every robot.
REACHED_HOLD_S = 1.0
# Wall s the world gets to finish (final truth, summary) after the launcher asked it to stop.
WORLD_STOP_GRACE_S = 10.0


class LaunchError(RuntimeError):
    """The fleet could not be started or a process crashed."""


FAULT_KINDS = ("kill", "freeze", "goals")
# Wall seconds a storm's `drho-world goal` waits for the agent's answer.
STORM_GOAL_WAIT_S = 30.0


@dataclass(frozen=True)
class Fault:
    """A fault the launcher injects: at sim ``at_sim_s``, SIGKILL robot ``robot``'s agent
    (``kill``), SIGSTOP it and SIGCONT it ``freeze_s`` wall seconds later (``freeze``), or
    replace its goal twice (``goals``; ``robot`` ``*``: every robot's): first with its start,
    then with its scenario goal again, each through a ``drho-world goal`` process of its own
    that waits for the agent's answer, the second as soon as the first is answered. Checked on
    construction (``ValueError``)."""

    kind: str
    robot: str
    at_sim_s: float
    freeze_s: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(
                f"fault: kind: expected one of {', '.join(FAULT_KINDS)}; got {self.kind!r}"
            )
        if (
            not isinstance(self.robot, str)
            or not self.robot
            or any(c.isspace() for c in self.robot)
        ):
            raise ValueError(f"fault: robot: expected a robot name; got {self.robot!r}")
        if self.robot == "*" and self.kind != "goals":
            raise ValueError(f"fault: robot: '*' (every robot) is for goals only; got {self.kind}")
        for name in ("at_sim_s", "freeze_s"):
            v = getattr(self, name)
            if (
                isinstance(v, bool)
                or not isinstance(v, (int, float))
                or not math.isfinite(v)
                or v < 0
            ):
                raise ValueError(f"fault: {name}: expected a finite number >= 0; got {v!r}")
            object.__setattr__(self, name, float(v))
        if self.kind == "freeze" and not self.freeze_s > 0:
            raise ValueError(f"fault: freeze_s: expected > 0 for a freeze; got {self.freeze_s!r}")
        if self.kind in ("kill", "goals") and self.freeze_s:
            raise ValueError(f"fault: freeze_s: a {self.kind} takes none; got {self.freeze_s!r}")

    @classmethod
    def of(cls, value) -> Fault:
        """A ``Fault`` from itself, a tuple ``(kind, robot, at_sim_s[, freeze_s])`` or its text
        (``kill disc1@5s``, ``freeze disc1@5s+3s``, as ``describe`` writes it)."""
        if isinstance(value, Fault):
            return value
        if isinstance(value, (tuple, list)):
            if not 3 <= len(value) <= 4:
                raise ValueError(
                    f"fault: expected (kind, robot, at_sim_s[, freeze_s]); got {value!r}"
                )
            kind, robot, at, *rest = value
            return cls(kind, robot, at, *(x or 0.0 for x in rest))
        if isinstance(value, str):
            kind, _, rest = value.strip().partition(" ")
            robot, at_sign, when = rest.strip().rpartition("@")
            at, plus, freeze = when.partition("+")
            try:
                if not at_sign or not at.endswith("s") or (plus and not freeze.endswith("s")):
                    raise ValueError
                at_s = float(at[:-1])
                freeze_s = float(freeze[:-1]) if plus else 0.0
            except ValueError:
                raise ValueError(
                    f"fault: expected 'kill ROBOT@Ts' or 'freeze ROBOT@Ts+Ds'; got {value!r}"
                ) from None
            return cls(kind, robot, at_s, freeze_s)
        raise ValueError(f"fault: expected a Fault, a tuple or a text; got {value!r}")

    def describe(self) -> str:
        """``kill disc1@5s`` or ``freeze disc1@5s+3s``; ``Fault.of(f.describe()) == f``."""
        text = f"{self.kind} {self.robot}@{self.at_sim_s:g}s"
        return text + (f"+{self.freeze_s:g}s" if self.kind == "freeze" else "")


@dataclass
class LaunchOptions:
    scenario: str = "default"
    record: str = "run.mcap"
    namespace: str = "default"
    lockstep: bool = True
    rtf: float = 1.0
    duration_s: float | None = None
    seed: int | None = None
    quiet: bool = False
    planner_config: str | None = None
    log_dir: str | None = None
    start_timeout_s: float = 60.0
    lockstep_timeout_s: float = 2.0
    lockstep_lag: int = 0
    port: int | None = None
    extra_agent_args: list[str] = field(default_factory=list)
    cpus: tuple[int, ...] | None = None  # pin every child to these CPUs (None: no pinning)
    faults: list[Fault] = field(default_factory=list)  # injected by the launcher mid-run
    foxglove_port: int | None = None  # also run `drho-world view` on this port (None: no view)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def accepts_tcp(port: int, timeout_s: float = 0.2) -> bool:
    """Whether something listens on loopback ``port`` (a bare connect, closed at once)."""
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=timeout_s):
            return True
    except OSError:
        return False


def describe_returncode(rc: int | None) -> str:
    """``exit status 1`` or ``killed by SIGKILL`` (Popen gives a signal as a negative code)."""
    if rc is None:
        return "still running"
    if rc >= 0:
        return f"exit status {rc}"
    try:
        return f"killed by {signal.Signals(-rc).name}"
    except ValueError:
        return f"killed by signal {-rc}"


@dataclass
class Death:
    """A child that died while the fleet ran (noticed by polling, so times are upper bounds)."""

    role: str
    name: str
    how: str  # "exit status 1", "killed by SIGKILL"
    returncode: int
    sim_s: float  # sim time the launcher had last heard of when it noticed
    wall_s: float  # wall s from the launcher's start to the notice

    def as_dict(self) -> dict:
        return {
            "role": self.role,
            "name": self.name,
            "how": self.how,
            "returncode": self.returncode,
            "sim_s": round(self.sim_s, 3),
            "wall_s": round(self.wall_s, 2),
        }


@dataclass
class Child:
    role: str  # "world", "recorder" or "agent"
    name: str
    proc: subprocess.Popen
    err_path: Path
    track: ProcTrack = field(default_factory=ProcTrack)

    @property
    def how_it_ended(self) -> str:
        return describe_returncode(self.proc.returncode)

    def last_stderr(self, n: int = 12) -> str:
        try:
            lines = self.err_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n:])


class Monitor:
    """The launcher's own Zenoh session: readiness tokens, progress from truth and trajectories."""

    def __init__(self, session, keys) -> None:
        import zenoh

        from protocol import ProtocolError, Trajectory, Truth, decode

        self._lock = threading.Lock()
        self.ready: set[str] = set()
        self.alive: set[str] = set()
        self.sim_t = 0.0
        self.reached = 0
        self.robots = 0
        self.cycles: dict[str, deque] = {}
        # Per robot, the sim time its current stay within tolerance of its goal began (None: not
        # there), from every truth sample: the world's all-reached hold, per robot.
        self.within_since: dict[str, float | None] = {}

        def on_truth(sample) -> None:
            try:
                t = decode(Truth, sample.payload.to_bytes())
            except ProtocolError:
                return
            if len(t.reached) != len(t.names):
                return
            with self._lock:
                if t.stamp < self.sim_t:
                    return  # out of order: a stay needs increasing time
                self.sim_t = t.stamp
                self.reached = int(t.reached.sum())
                self.robots = len(t.names)
                for name, flag in zip(t.names, t.reached, strict=True):
                    if not flag:
                        self.within_since[name] = None
                    elif self.within_since.get(name) is None:
                        self.within_since[name] = t.stamp

        def on_traj(sample) -> None:
            # Trajectories, not diag: one per plan cycle as well, but a tenth of the bytes (diag
            # carries the cycle's region polygons) to move and decode.
            try:
                d = decode(Trajectory, sample.payload.to_bytes())
            except ProtocolError:
                return
            name = str(sample.key_expr).split("/")[-2]
            with self._lock:
                self.cycles.setdefault(name, deque(maxlen=50)).append(d.stamp)

        def on_token(sample, into: set) -> None:
            leaf = str(sample.key_expr).rsplit("/", 1)[-1]
            with self._lock:
                if sample.kind == zenoh.SampleKind.DELETE:
                    into.discard(leaf)
                else:
                    into.add(leaf)

        lv = session.liveliness()
        self._subs = [
            session.declare_subscriber(keys.truth(), on_truth),
            session.declare_subscriber(f"{keys.prefix}/robot/*/traj", on_traj),
            lv.declare_subscriber(
                f"{keys.prefix}/ready/*", lambda s: on_token(s, self.ready), history=True
            ),
            lv.declare_subscriber(
                keys.alive_all(), lambda s: on_token(s, self.alive), history=True
            ),
        ]

    def held_s(self, names) -> float | None:
        """Sim s for which every robot in ``names`` has been within tolerance of its final goal
        (None while one is not, or has not been heard of)."""
        with self._lock:
            since = [self.within_since.get(n) for n in names]
            if any(s is None for s in since):
                return None
            return self.sim_t - max(since, default=self.sim_t)

    def reached_of(self, names) -> int:
        with self._lock:
            return sum(self.within_since.get(n) is not None for n in names)

    def plan_rate_hz(self) -> float | None:
        """Mean plan rate over agents in sim time (cycles per sim second, recent window)."""
        with self._lock:
            rates = [
                (len(q) - 1) / (q[-1] - q[0])
                for q in self.cycles.values()
                if len(q) > 2 and q[-1] > q[0]
            ]
        return sum(rates) / len(rates) if rates else None

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass


class Launcher:
    def __init__(self, opts: LaunchOptions, out=sys.stderr) -> None:
        self.opts = opts
        self.out = out
        self.children: list[Child] = []
        self.deaths: list[Death] = []
        self._stop = threading.Event()
        self._faults = [Fault.of(f) for f in opts.faults]  # not yet injected
        self._frozen: list[tuple[float, Child, Fault]] = []  # (wall time to SIGCONT, ...)
        # Goal storms under way: [robot, goals (x, y) still to send, its goal process or None].
        self._storm: list[list] = []
        self._robots: dict = {}  # name -> RobotSpec, once the scenario is loaded
        self.storm_answers: list[tuple[str, int]] = []  # (robot, exit status of its goal tool)
        self.port = opts.port or free_port()
        record = Path(opts.record)
        self.log_dir = Path(opts.log_dir) if opts.log_dir else record.with_suffix(".logs")

    @property
    def hub(self) -> str:
        """The world's endpoint, which every other process connects to."""
        return f"tcp/127.0.0.1:{self.port}"

    # -- processes -------------------------------------------------------------------------
    def _spawn(self, role: str, name: str, argv: list[str]) -> Child:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        out = (self.log_dir / f"{name}.out").open("w")
        err_path = self.log_dir / f"{name}.err"
        err = err_path.open("w")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        cpus = self.opts.cpus

        def preexec() -> None:
            die_with_parent()
            if cpus:
                os.sched_setaffinity(0, cpus)

        proc = subprocess.Popen(
            [sys.executable, *argv],
            stdout=out,
            stderr=err,
            stdin=subprocess.DEVNULL,
            env=env,
            preexec_fn=preexec,
        )
        out.close()
        err.close()
        child = Child(role, name, proc, err_path)
        self.children.append(child)
        return child

    def _net(self, hub: bool = False) -> list[str]:
        if hub:
            return ["--listen", self.hub]
        return ["--connect", self.hub, "--listen", "tcp/127.0.0.1:0"]

    def _scenario_arg(self) -> str:
        """What every process loads: a file's absolute path, or the built-in name with the seed
        folded in for random scenarios (``random-swap-10-s3``), so world and agents build the same
        layout from the name alone."""
        from protocol.scenario import seeded_name

        s = self.opts.scenario
        if Path(s).is_file():
            return str(Path(s).resolve())
        return seeded_name(s, self.opts.seed) if self.opts.seed is not None else s

    def start_world(self, n_robots: int) -> Child:
        o = self.opts
        argv = [
            "-m",
            "drho_world",
            "run",
            self._scenario_arg(),
            "--namespace",
            o.namespace,
            "--quiet",
            "--stop-when-reached",
            "--rtf",
            str(o.rtf),
            "--wait-agents",
            str(o.start_timeout_s),
            *self._net(hub=True),
        ]
        if o.lockstep:
            argv += [
                "--lockstep",
                "--lockstep-timeout",
                str(o.lockstep_timeout_s),
                "--lockstep-lag",
                str(o.lockstep_lag),
            ]
        if o.duration_s is not None:
            argv += ["--duration", str(o.duration_s)]
        if o.seed is not None:
            argv += ["--seed", str(o.seed)]
        return self._spawn("world", "world", argv)

    def start_recorder(self) -> Child:
        argv = [
            "-m",
            "drho_world",
            "record",
            "--out",
            str(Path(self.opts.record).resolve()),
            "--namespace",
            self.opts.namespace,
            *self._net(),
        ]
        return self._spawn("recorder", "recorder", argv)

    def start_view(self) -> Child:
        """`drho-world view`: the run served live to Foxglove. Nothing waits for it, and its
        death is announced but never ends the run."""
        argv = [
            "-m",
            "drho_world",
            "view",
            "--namespace",
            self.opts.namespace,
            "--port",
            str(self.opts.foxglove_port),
            *self._net(),
        ]
        return self._spawn("view", "view", argv)

    def start_agent(self, name: str) -> Child:
        o = self.opts
        argv = [
            "-m",
            "drho_agent",
            "run",
            "--robot",
            name,
            "--scenario",
            self._scenario_arg(),
            "--namespace",
            o.namespace,
            *self._net(),
            *o.extra_agent_args,
        ]
        if o.planner_config:
            argv += ["--planner-config", str(Path(o.planner_config).resolve())]
        return self._spawn("agent", name, argv)

    def _crashed(self) -> Child | None:
        for c in self.children:
            if c.role == "view":  # the run does not need it
                continue
            rc = c.proc.poll()
            if rc is not None and (c.role != "world" or rc not in (0,)):
                return c
        return None

    def _note_deaths(self, monitor: Monitor, wall0: float) -> None:
        """Record and announce agents and the recorder that died since the last call; the run
        goes on without them (the world's death is the caller's: it ends the run)."""
        noted = {(d.role, d.name) for d in self.deaths}
        for c in self.children:
            if c.role == "world" or (c.role, c.name) in noted or c.proc.poll() is None:
                continue
            d = self._note_death(c, monitor, wall0)
            if c.role == "agent":
                self._say(
                    f"launch: agent {c.name} died ({d.how}) at sim {d.sim_s:.1f} s; its robot "
                    "brakes and stays where it stops; the run goes on"
                )
            elif c.role == "view":
                self._say(
                    f"launch: the Foxglove view died ({d.how}) at sim {d.sim_s:.1f} s; the run "
                    "goes on without it"
                )
            else:
                rec = self.opts.record
                self._say(
                    f"launch: the recorder died ({d.how}) at sim {d.sim_s:.1f} s; {rec} keeps "
                    f"everything up to then (`drho-world recover {rec} OUT` rewrites it as a "
                    "complete MCAP); the run goes on unrecorded"
                )
            # A kill from outside leaves nothing to explain; an exit or a crash signal may.
            if c.proc.returncode not in (-signal.SIGKILL, -signal.SIGTERM, -signal.SIGINT):
                tail = c.last_stderr()
                if tail:
                    self._say(f"--- last stderr lines of {c.name} ---\n{tail}\n---")

    def _note_death(self, c: Child, monitor: Monitor, wall0: float) -> Death:
        d = Death(
            c.role,
            c.name,
            c.how_it_ended,
            c.proc.returncode,
            monitor.sim_t,
            time.monotonic() - wall0,
        )
        self.deaths.append(d)
        return d

    def _inject_faults(self, monitor: Monitor) -> None:
        """Carry out the scheduled faults whose sim time has come, and end freezes whose wall
        time is up."""
        now = time.monotonic()
        for f in [f for f in self._faults if monitor.sim_t >= f.at_sim_s]:
            self._faults.remove(f)
            if f.kind == "goals":
                for name in self._robots if f.robot == "*" else [f.robot]:
                    spec = self._robots[name]
                    goals = deque([tuple(spec.start_xy), tuple(spec.final_goal)])
                    self._storm.append([name, goals, None])
                self._say(f"launch: fault: goal storm on {f.robot} at sim {monitor.sim_t:.1f} s")
                continue
            c = next((c for c in self.children if c.role == "agent" and c.name == f.robot), None)
            if c is None or c.proc.poll() is not None:
                self._say(f"launch: fault {f.describe()}: agent {f.robot} is not running; skipped")
                continue
            if f.kind == "kill":
                c.proc.send_signal(signal.SIGKILL)
                self._say(f"launch: fault: SIGKILL to agent {f.robot} at sim {monitor.sim_t:.1f} s")
            else:
                c.proc.send_signal(signal.SIGSTOP)
                self._frozen.append((now + f.freeze_s, c, f))
                self._say(
                    f"launch: fault: SIGSTOP to agent {f.robot} at sim {monitor.sim_t:.1f} s "
                    f"for {f.freeze_s:g} s of wall time"
                )
        for item in [x for x in self._frozen if now >= x[0]]:
            self._frozen.remove(item)
            self._thaw(item[1], f"at sim {monitor.sim_t:.1f} s")
        self._storm_step()

    def _storm_step(self) -> None:
        """Send each stormed robot's next goal once its last one was answered."""
        for entry in list(self._storm):
            name, goals, proc = entry
            if proc is not None:
                rc = proc.poll()
                if rc is None:
                    continue
                self.storm_answers.append((name, rc))
                if rc != 0:
                    self._say(f"launch: goal storm: {name}'s goal was not accepted (exit {rc})")
            if not goals:
                self._storm.remove(entry)
                continue
            x, y = goals.popleft()
            self.log_dir.mkdir(parents=True, exist_ok=True)
            with (self.log_dir / f"goal-{name}.out").open("a") as log:
                entry[2] = subprocess.Popen(
                    [
                        sys.executable,
                        *("-m", "drho_world", "goal", name, repr(float(x)), repr(float(y))),
                        *("--namespace", self.opts.namespace),
                        *("--wait", str(STORM_GOAL_WAIT_S), *self._net()),
                    ],
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL,
                    preexec_fn=die_with_parent,
                )

    def _thaw(self, c: Child, when: str) -> None:
        if c.proc.poll() is None:
            c.proc.send_signal(signal.SIGCONT)
            self._say(f"launch: fault: SIGCONT to agent {c.name} {when}")

    def _live_robots(self, names: list[str]) -> list[str]:
        dead = {d.name for d in self.deaths if d.role == "agent"}
        return [n for n in names if n not in dead]

    def stop_all(self) -> None:
        """The world (if still running), then the agents, then the recorder last, so it still
        records everyone's final messages."""
        for _, _, proc in self._storm:  # goal tools still waiting for an answer
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait(5)
        self._storm.clear()
        for role, grace in (("world", 10.0), ("agent", 10.0), ("view", 10.0), ("recorder", 30.0)):
            group = [c for c in self.children if c.role == role and c.proc.poll() is None]
            for c in group:
                try:
                    c.proc.send_signal(signal.SIGTERM)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + grace
            for c in group:
                try:
                    c.proc.wait(max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    self._say(f"launch: {c.name} did not stop on SIGTERM; killing it")
                    c.proc.kill()
                    c.proc.wait(5)

    def _say(self, msg: str) -> None:
        print(msg, file=self.out, flush=True)

    # -- the run ---------------------------------------------------------------------------
    def run(self) -> int:
        from protocol import Keys
        from protocol.scenario import ScenarioError, load_scenario
        from protocol.transport import TransportOptions, open_session

        o = self.opts
        try:
            scenario = load_scenario(self._scenario_arg())
        except ScenarioError as exc:
            self._say(f"drho-world launch: {exc}")
            return EXIT_USAGE
        keys = Keys(o.namespace)
        names = [r.name for r in scenario.robots]
        if o.cpus and not set(o.cpus) <= os.sched_getaffinity(0):
            have = ", ".join(map(str, sorted(os.sched_getaffinity(0))))
            self._say(f"drho-world launch: cpus {list(o.cpus)}: only CPUs {have} are available")
            return EXIT_USAGE
        if o.foxglove_port and accepts_tcp(o.foxglove_port):
            self._say(f"drho-world launch: --foxglove: port {o.foxglove_port} is already in use")
            return EXIT_USAGE
        self._robots = {r.name: r for r in scenario.robots}
        unknown = sorted({f.robot for f in self._faults} - set(names) - {"*"})
        if unknown:
            self._say(f"drho-world launch: fault: no robot {unknown[0]!r} in {scenario.name!r}")
            return EXIT_USAGE
        self._say(
            f"launch: scenario {scenario.name!r}, {len(names)} robots, hub {self.hub}, "
            f"namespace {o.namespace!r}, logs in {self.log_dir}/"
            + (", lockstep" if o.lockstep else f", rtf {o.rtf:g}")
        )
        from protocol.reachability import sealed_goals

        for sealed in sealed_goals(scenario):  # the run then measures who arrives first
            self._say(f"launch: warning: {sealed.describe()} (drho-world scenarios --check)")
        wall0 = time.monotonic()
        try:
            world = self._start_hub(len(names))
        except (LaunchError, KeyboardInterrupt) as exc:
            self._say(f"launch: {str(exc) or 'interrupted'}")
            self.stop_all()
            return EXIT_CRASH if isinstance(exc, LaunchError) else EXIT_FAILED
        session = open_session(TransportOptions("peer", ["tcp/127.0.0.1:0"], [self.hub]))
        monitor = Monitor(session, keys)
        run_t0 = run_t1 = None  # wall times the fleet started running (all agents up) and ended
        status = EXIT_OK
        crashed: Child | None = None
        try:
            self.start_recorder()
            if not self._wait(lambda: "recorder" in monitor.ready, o.start_timeout_s):
                crashed = self._crashed()
                raise LaunchError("the recorder did not become ready")
            if o.foxglove_port is not None:
                self.start_view()
                where = f"ws://127.0.0.1:{o.foxglove_port}" if o.foxglove_port else "a free port"
                self._say(f"launch: Foxglove view on {where} (its log: {self.log_dir}/view.out)")
            for n in names:
                self.start_agent(n)
            if not self._wait(lambda: set(names) <= monitor.alive, o.start_timeout_s):
                crashed = self._crashed()
                missing = sorted(set(names) - monitor.alive)
                raise LaunchError(f"agents never came up: {', '.join(missing)}")
            run_t0 = time.monotonic()
            self._say(f"launch: all {len(names)} agents up after {run_t0 - wall0:.1f} s; running")
            last_progress = 0.0
            stop_deadline = None  # wall time by which the world must have obeyed our SIGTERM
            while world.proc.poll() is None and not self._stop.is_set():
                if self._faults or self._frozen or self._storm:
                    self._inject_faults(monitor)
                self._note_deaths(monitor, wall0)
                for c in self.children:
                    if c.proc.poll() is None:  # a reaped pid may be reused: skip the dead
                        c.track.update(c.proc.pid)
                now = time.monotonic()
                live = self._live_robots(names)
                if stop_deadline is None and len(live) < len(names):
                    # The world's own end waits for every robot, the dead agents' too.
                    done = self._survivors_done(monitor, live, len(names))
                    if done:
                        self._say(f"launch: {done}; ending the run")
                        world.proc.send_signal(signal.SIGTERM)
                        stop_deadline = now + WORLD_STOP_GRACE_S
                elif stop_deadline is not None and now > stop_deadline:
                    self._say("launch: the world did not stop on SIGTERM")
                    break  # stop_all kills it
                if not o.quiet and now - last_progress >= 1.0:
                    last_progress = now
                    self._progress(monitor, now - run_t0, len(names), len(names) - len(live))
                time.sleep(0.1)
            run_t1 = time.monotonic()
            self._note_deaths(monitor, wall0)  # one that died as the world ended
            if world.proc.returncode not in (0, None):
                crashed = world
                raise LaunchError(
                    f"the world died ({world.how_it_ended}) at sim {monitor.sim_t:.1f} s; "
                    "nothing can go on without it"
                )
            time.sleep(0.3)  # let the last diag/truth reach the recorder
        except LaunchError as exc:
            status = EXIT_CRASH
            self._say(f"launch: {exc}")
            if crashed is not None:
                # The world, or a process that died before the fleet ran: listed with the rest.
                if not any((d.role, d.name) == (crashed.role, crashed.name) for d in self.deaths):
                    self._note_death(crashed, monitor, wall0)
                tail = crashed.last_stderr()
                if tail:
                    self._say(f"--- last stderr lines of {crashed.name} ---\n{tail}\n---")
        except KeyboardInterrupt:
            self._say("launch: interrupted; stopping the fleet")
            status = EXIT_FAILED
        finally:
            if not o.quiet:
                print("", file=self.out)
            for c in self.children:
                if c.proc.poll() is None:
                    c.track.update(c.proc.pid)
            monitor.close()
            session.close()
            for _, c, _ in self._frozen:  # a stopped process would not see SIGTERM
                self._thaw(c, "as the run ends")
            self._frozen.clear()
            self.stop_all()
        wall = time.monotonic() - wall0
        running = run_t1 - run_t0 if run_t0 is not None and run_t1 is not None else None
        live = self._live_robots(names)
        end = {  # the launcher's own view of the last truth, for when the recording stops early
            "sim_s": round(monitor.sim_t, 3),
            "robots": len(names),
            "reached": monitor.reached_of(names),
            "live_robots": len(live),
            "live_reached": monitor.reached_of(live),
        }
        return self._summarize(status, wall, monitor.sim_t, running, end)

    def _survivors_done(self, m: Monitor, live: list[str], n: int) -> str | None:
        """Why a run that lost agents is over (None: it is not): every robot whose agent lives
        has held its final goal for ``REACHED_HOLD_S``, or no agent is left."""
        if not live:
            return "no agent is left"
        held = m.held_s(live)
        if held is not None and held >= REACHED_HOLD_S - 1e-3:
            return (
                f"every robot whose agent lives ({len(live)} of {n}) has held its final goal "
                f"for {REACHED_HOLD_S:g} s"
            )
        return None

    def _start_hub(self, n_robots: int, attempts: int = 3) -> Child:
        """Start the world and return once it listens on the hub port, before any other session
        binds a port of its own: a free port is only picked, not held, so a session listening
        on port 0 in between may be handed the very same one. If the world still finds its
        picked port taken, pick another (an explicit ``--port`` is not replaced)."""
        attempt = 1
        while True:
            if accepts_tcp(self.port):  # someone else's listener, there before the world
                if self.opts.port is not None:
                    raise LaunchError(f"port {self.port} (--port) is already in use")
                self._repick("was already in use")
            world = self.start_world(n_robots)
            deadline = time.monotonic() + self.opts.start_timeout_s
            while world.proc.poll() is None:
                if accepts_tcp(self.port):
                    return world
                if time.monotonic() > deadline:
                    raise LaunchError(
                        f"the world did not listen on {self.hub} within "
                        f"{self.opts.start_timeout_s:g} s"
                    )
                time.sleep(0.05)
            tail = world.last_stderr()
            self.children.remove(world)
            if self.opts.port is not None or "already in use" not in tail or attempt == attempts:
                raise LaunchError(
                    f"the world exited with status {world.proc.returncode} before "
                    f"listening on {self.hub}\n--- last stderr lines of world ---"
                    f"\n{tail}\n---"
                )
            self._repick("was taken before the world bound it")
            attempt += 1

    def _repick(self, why: str) -> None:
        old, self.port = self.port, free_port()
        self._say(f"launch: port {old} {why}; the hub is {self.hub} instead")

    def _wait(self, pred, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if pred():
                return True
            if self._crashed() is not None:
                return False
            time.sleep(0.05)
        return False

    def _progress(self, m: Monitor, wall_s: float, n: int, dead_agents: int = 0) -> None:
        rate = m.plan_rate_hz()
        rtf = m.sim_t / wall_s if wall_s > 0 else 0.0
        line = (
            f"t={m.sim_t:6.1f}s  rtf={rtf:4.2f}  reached {m.reached}/{n}"
            + (f" ({dead_agents} agents dead)" if dead_agents else "")
            + (f"  plan {rate:4.1f} Hz" if rate else "")
        )
        end = "\r" if self.out.isatty() else "\n"
        print(line, end=end, file=self.out, flush=True)

    def _summarize(
        self,
        status: int,
        wall_s: float,
        sim_s: float,
        running_s: float | None = None,
        end: dict | None = None,
    ) -> int:
        """Inspect the recording and print its summary, the processes that died and the process
        table. ``sim_s``: the launcher's last heard sim time. ``running_s``: the wall time from
        all agents up to the world's exit (the real-time factor is taken over it: the start-up
        before it, ~4 s of nine Python processes importing on 2 cores, is no simulation).
        ``end``: the launcher's own view of the last truth (robots at their goals)."""
        from drho_world.recording.metrics import format_summary
        from drho_world.recording.report import read_metrics

        path = Path(self.opts.record)
        recorder_death = next((d for d in self.deaths if d.role == "recorder"), None)
        try:
            report, truncated = read_metrics(str(path))
        except Exception as exc:  # a crashed run may leave an unreadable file
            self._say(f"launch: could not inspect {path}: {exc}")
            if self.deaths:
                print(format_deaths([d.as_dict() for d in self.deaths]), flush=True)
            return status if status != EXIT_OK else EXIT_CRASH
        # A recording cut short by its recorder's death ends early; the run went on.
        if recorder_death is None:
            sim_s = report.get("duration_s") or sim_s
        # A process that died ran only up to its death: its CPU per sim second of its own life.
        lived_s = {(d.role, d.name): d.sim_s for d in self.deaths if d.sim_s > 0}
        report["processes"] = {
            c.name: {
                "role": c.role,
                "cpu_s": round(c.track.cpu_s, 2),
                "cpu_s_per_sim_s": (
                    round(c.track.cpu_s / lived_s.get((c.role, c.name), sim_s), 3)
                    if sim_s
                    else None
                ),
                "peak_rss_mb": round(c.track.peak_rss_mb, 1),
                "first_rss_mb": (
                    round(c.track.first_rss_mb, 1) if c.track.first_rss_mb is not None else None
                ),
            }
            for c in self.children
        }
        report["wall_s"] = round(wall_s, 2)
        report["running_wall_s"] = round(running_s, 2) if running_s else None
        report["rtf"] = round(sim_s / running_s, 3) if running_s and sim_s else None
        report["died"] = [d.as_dict() for d in self.deaths]
        report["end"] = end
        report["recording_truncated"] = truncated
        print(format_summary(report), flush=True)
        if recorder_death is not None:
            covered = report.get("duration_s")
            line = (
                f"\nthe recorder died at sim {recorder_death.sim_s:.1f} s: the figures above "
                f"cover the recording only up to sim {covered or 0.0:.2f} s"
                + (f" (it stops: {truncated})" if truncated else "")
            )
            if end is not None:
                line += (
                    f"; at the run's end (sim {end['sim_s']:.1f} s) the world reported "
                    f"{end['reached']} / {end['robots']} robots at their goals"
                )
            print(line, flush=True)
        if self.deaths:
            print(format_deaths(report["died"], end), flush=True)
        print(format_processes(report["processes"], sim_s, wall_s, running_s), flush=True)
        self.report = report
        if status != EXIT_OK:
            return status
        if self.deaths:  # even when every surviving robot arrived
            return EXIT_CRASH
        return EXIT_OK if report.get("success") else EXIT_FAILED


def format_deaths(died: list[dict], end: dict | None = None) -> str:
    """The processes that died during the run (role, name, how, when) and, with ``end``, how
    the robots whose agents lived fared by the launcher's last truth."""
    lines = ["", f"processes that died ({len(died)}; exit status {EXIT_CRASH}):"]
    for d in died:
        lines.append(
            f"  {d['role']:<9} {d['name']:<16} {d['how']:<20} at sim {d['sim_s']:.2f} s, "
            f"{d['wall_s']:.1f} s wall after the launch"
        )
    agents = sum(d["role"] == "agent" for d in died)
    if end is not None and agents:
        lines.append(
            f"robots whose agents lived: {end['live_reached']} / {end['live_robots']} at their "
            f"goals at the end (sim {end['sim_s']:.1f} s)"
        )
    return "\n".join(lines)


def format_processes(
    procs: dict, sim_s: float, wall_s: float, running_s: float | None = None
) -> str:
    """The resource table: CPU seconds per simulated second and peak memory per process; with
    ``running_s`` (wall s from all agents up to the end), the real-time factor over it."""
    head = f"processes (sim {sim_s:.1f} s in {wall_s:.1f} s wall"
    if running_s and running_s > 0:
        head += (
            f": {running_s:.1f} s running at {sim_s / running_s:.2f} x real time, "
            f"{wall_s - running_s:.1f} s starting and stopping"
        )
    lines = [head + "):", f"  {'name':<16}{'role':<10}{'cpu s':>8}{'cpu/sim s':>11}{'peak MB':>9}"]
    for name, p in procs.items():
        per = "-" if p["cpu_s_per_sim_s"] is None else f"{p['cpu_s_per_sim_s']:.3f}"
        lines.append(
            f"  {name:<16}{p['role']:<10}{p['cpu_s']:>8.1f}{per:>11}{p['peak_rss_mb']:>9.1f}"
        )
    return "\n".join(lines)
