"""The ``deploy/`` Zenoh layouts, proven with a real ``drho-agent router`` process on loopback.

Every config in ``deploy/`` must load; three robots connected only to a router must hear each
other on ``fleet/state``; the ACL router must drop what a robot may not send or hear; the TLS
router must carry a put between two certificate holders and refuse a stranger. The deploy files
name real-fleet endpoints and ``/etc/drho/...`` paths: tests override endpoints with the same
flags an operator would use, and copy a file to a tmp dir with test paths where a path is needed.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
from pathlib import Path

import pytest

from tests.helpers import REPO, wait_for

pytestmark = pytest.mark.integration

DEPLOY = REPO / "deploy"
EXPECTED_MODES = {
    "router.json5": "router",
    "router-tls.json5": "router",
    "acl-router.json5": "router",
    "robot-client.json5": "client",
    "robot-peer.json5": "peer",
    "robot-tls.json5": "client",
}


# -- helpers ------------------------------------------------------------------------------------


def copy_with(name: str, tmp_path: Path, replace: dict[str, str]) -> Path:
    """``deploy/<name>`` copied to ``tmp_path`` with each placeholder replaced (all must occur)."""
    text = (DEPLOY / name).read_text()
    for old, new in replace.items():
        assert old in text, f"{name} no longer contains {old!r}"
        text = text.replace(old, new)
    out = tmp_path / name
    out.write_text(text)
    return out


def start_router(procs, config: Path, endpoint: str, name: str = "router"):
    """A ``drho-agent router`` process; returns (process, its zid) once it says it listens."""
    proc = procs.start(
        "router",
        "--zenoh-config",
        str(config),
        "--listen",
        endpoint,
        module="drho_agent",
        name=name,
    )

    def listening():
        if proc.poll() is not None:
            out, err = procs.output(proc)
            pytest.fail(f"router exited with {proc.returncode}: {out}{err}")
        line = next((ln for ln in procs.output(proc)[0].splitlines() if "listening on" in ln), None)
        return line

    line = wait_for(listening, timeout=20, what="the router to listen")
    assert endpoint in line, line  # it reports the endpoint it was told to use
    zid = line.split("drho-agent router: ", 1)[1].split()[0]
    return proc, zid


def open_from(config: Path, connect: str, listen: str | None = None, **extra):
    """A session from a deploy file, endpoints overridden like ``--connect``/``--listen`` do.

    ``extra``: more config keys (``/`` in a key written as ``__``), values JSON-encoded.
    """
    import zenoh

    cfg = zenoh.Config.from_file(str(config))
    cfg.insert_json5("connect/endpoints", json.dumps([connect]))
    if listen is not None:
        cfg.insert_json5("listen/endpoints", json.dumps([listen]))
    for key, value in extra.items():
        cfg.insert_json5(key.replace("__", "/"), json.dumps(value))
    return zenoh.open(cfg)


class Heard:
    """Payloads (and keys) a session received, in arrival order."""

    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []

    def __call__(self, sample) -> None:
        self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def keys(self) -> list[str]:
        return [k for k, _ in self.items]

    def payloads(self) -> set[bytes]:
        return {p for _, p in self.items}


@pytest.fixture
def sessions():
    opened = []
    yield opened
    for s in reversed(opened):
        try:
            s.close()
        except Exception:
            pass


# -- 1. every config loads ----------------------------------------------------------------------


def test_every_deploy_config_loads_with_the_expected_mode_and_takes_endpoint_overrides():
    import zenoh

    files = sorted(p.name for p in DEPLOY.glob("*.json5"))
    assert set(EXPECTED_MODES) <= set(files), files
    for name in files:
        cfg = zenoh.Config.from_file(str(DEPLOY / name))
        assert json.loads(cfg.get_json("mode")) == EXPECTED_MODES.get(name), name
        # Real fleets name their endpoints explicitly; none relies on multicast scouting.
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False, name
        cfg.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
        cfg.insert_json5("connect/endpoints", json.dumps(["tcp/127.0.0.1:7447"]))
        assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"], name
    acl = json.loads(
        zenoh.Config.from_file(str(DEPLOY / "acl-router.json5")).get_json("access_control")
    )
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rule_ids = {r["id"] for r in acl["rules"]}
    for policy in acl["policies"]:  # every policy names rules and subjects that exist
        assert set(policy["rules"]) <= rule_ids, policy
        assert set(policy["subjects"]) <= {s["id"] for s in acl["subjects"]}, policy


# -- 2. routing proof: three robots that only know the router ---------------------------------


@pytest.mark.parametrize("layout", ["client", "peer"])
def test_three_robots_connected_to_a_router_each_hear_the_other_two(
    layout, procs, port, ns, sessions
):
    import zenoh

    endpoint = f"tcp/127.0.0.1:{port}"
    router, router_zid = start_router(procs, DEPLOY / "router.json5", endpoint)
    cfg = DEPLOY / f"robot-{layout}.json5"
    listen = "tcp/127.0.0.1:0" if layout == "peer" else None
    key = f"drho/{ns}/fleet/state"
    tags = [f"robot{i}".encode() for i in range(3)]
    heard, pubs = [], []
    for _ in tags:
        s = open_from(cfg, endpoint, listen)
        sessions.append(s)
        h = Heard()
        s.declare_subscriber(key, h, allowed_origin=zenoh.Locality.REMOTE)
        heard.append(h)
        pubs.append(s.declare_publisher(key))
    if layout == "client":
        for s in sessions:  # a client's one link is to the router, so the router routed
            assert [str(z) for z in s.info.routers_zid()] == [router_zid]

    def everyone_heard_the_others():
        for pub, tag in zip(pubs, tags, strict=True):
            pub.put(tag)
        return all(len(h.payloads()) >= 2 for h in heard)

    wait_for(
        everyone_heard_the_others,
        timeout=20,
        interval=0.05,
        what="each robot to hear the other two",
    )
    for i, h in enumerate(heard):
        assert h.payloads() == set(tags) - {tags[i]}, (i, h.payloads())  # others, never itself
    if layout == "peer":  # the router introduced them; the data went over direct links
        for s in sessions:
            assert len(s.info.peers_zid()) == 2, s.info.peers_zid()
    for s in sessions:
        s.close()
    sessions.clear()
    assert procs.stop(router) == 0
    assert "stopped" in procs.output(router)[1]


# -- 3. access control --------------------------------------------------------------------------


def test_acl_router_delivers_what_a_robot_may_send_and_drops_the_rest(
    procs, port, ns, tmp_path, sessions
):
    import zenoh

    users = tmp_path / "users.txt"
    users.write_text("world:w-secret\noperator:o-secret\na:a-secret\nb:b-secret\n")
    users.chmod(0o600)
    config = copy_with("acl-router.json5", tmp_path, {"/etc/drho/zenoh-users.txt": str(users)})
    endpoint = f"tcp/127.0.0.1:{port}"
    start_router(procs, config, endpoint)
    client = DEPLOY / "robot-client.json5"

    def login(user: str, password: str):
        s = open_from(
            client,
            endpoint,
            transport__auth__usrpwd__user=user,
            transport__auth__usrpwd__password=password,
        )
        sessions.append(s)
        return s

    world, a, b = login("world", "w-secret"), login("a", "a-secret"), login("b", "b-secret")
    operator = login("operator", "o-secret")
    k = f"drho/{ns}"

    # The world (allowed everything) listens to every robot's trajectory and liveliness.
    trajs, tokens = Heard(), []
    world.declare_subscriber(f"{k}/robot/*/traj", trajs)
    world.liveliness().declare_subscriber(
        f"{k}/alive/*", lambda s: tokens.append((str(s.key_expr), s.kind)), history=True
    )
    # b asks for a's odometry (denied), then for the clock (allowed): the router handles b's
    # declarations in order, so once b hears the clock its odom request has been decided.
    b_odom, b_clock = Heard(), Heard()
    b.declare_subscriber(f"{k}/robot/a/odom", b_odom)
    b.declare_subscriber(f"{k}/clock", b_clock)
    a_odom, b_state, a_goal = Heard(), Heard(), Heard()
    a.declare_subscriber(f"{k}/robot/a/odom", a_odom)
    a.declare_subscriber(f"{k}/robot/a/goal", a_goal)
    b.declare_subscriber(f"{k}/fleet/state", b_state, allowed_origin=zenoh.Locality.REMOTE)

    # a impersonates b (denied) before it speaks for itself (allowed), every round.
    spoof = a.declare_publisher(f"{k}/robot/b/traj")
    own = a.declare_publisher(f"{k}/robot/a/traj")
    state = a.declare_publisher(f"{k}/fleet/state")
    odom_pub = world.declare_publisher(f"{k}/robot/a/odom")
    clock_pub = world.declare_publisher(f"{k}/clock")
    steer = operator.declare_publisher(f"{k}/robot/a/traj")  # an operator may not steer: denied
    goal = operator.declare_publisher(f"{k}/robot/a/goal")
    a.liveliness().declare_token(f"{k}/alive/b")  # a pretending b's agent is up: denied
    a.liveliness().declare_token(f"{k}/alive/a")
    # A client sends a publication only while it knows of a matching subscriber: a must learn
    # of the world's wildcard subscription (or its trajectories would stop), and the spoof is
    # then really sent by a and dropped by the router.
    wait_for(
        lambda: all(p.matching_status.matching for p in (spoof, own, state, steer, goal)),
        timeout=20,
        what="a's publishers to see their subscribers",
    )

    def all_allowed_arrived():
        spoof.put(b"spoofed")
        own.put(b"own")
        state.put(b"state")
        odom_pub.put(b"odom")
        clock_pub.put(b"clock")
        steer.put(b"steered")
        goal.put(b"goal")
        return (
            trajs.items
            and a_odom.items
            and b_clock.items
            and b_state.items
            and a_goal.items
            and any(key.endswith("/alive/a") for key, _ in tokens)
        )

    wait_for(all_allowed_arrived, timeout=20, interval=0.05, what="the allowed messages")
    # Each denied message was sent before an allowed one on the same link, so it would have
    # arrived first had the router let it through.
    assert set(trajs.keys()) == {f"{k}/robot/a/traj"}, trajs.keys()
    assert trajs.payloads() == {b"own"}
    assert b_odom.items == [], "b received a's odometry"
    assert a_odom.payloads() == {b"odom"} and b_state.payloads() == {b"state"}
    assert a_goal.payloads() == {b"goal"}
    assert {key for key, _ in tokens} == {f"{k}/alive/a"}, tokens


# -- 4. mutual TLS ------------------------------------------------------------------------------


def make_certs(out: Path, *clients: str) -> None:
    subprocess.run(
        [
            "bash",
            str(DEPLOY / "tls" / "make-certs.sh"),
            str(out),
            "IP:127.0.0.1,DNS:localhost",
            *clients,
        ],
        check=True,
        capture_output=True,
        timeout=30,
    )


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed")
def test_tls_router_carries_a_put_between_certificate_holders_and_refuses_a_stranger(
    procs, port, ns, tmp_path, sessions
):
    import zenoh

    certs, rogue = tmp_path / "certs", tmp_path / "rogue"
    make_certs(certs, "a", "b")
    make_certs(rogue, "a")  # same names, another CA
    config = copy_with("router-tls.json5", tmp_path, {"/etc/drho/tls/": f"{certs}/"})
    endpoint = f"tls/127.0.0.1:{port}"
    start_router(procs, config, endpoint)

    def robot_config(name: str, cert_dir: Path) -> Path:
        """robot-tls.json5 trusting the fleet CA, showing ``cert_dir``'s certificate ``name``."""
        d = tmp_path / f"{name}-{cert_dir.name}"
        d.mkdir()
        return copy_with(
            "robot-tls.json5",
            d,
            {
                "/etc/drho/tls/ca.pem": str(certs / "ca.pem"),
                "/etc/drho/tls/robot.pem": str(cert_dir / f"{name}.pem"),
                "/etc/drho/tls/robot.key": str(cert_dir / f"{name}.key"),
            },
        )

    a = open_from(robot_config("a", certs), endpoint)
    sessions.append(a)
    b = open_from(robot_config("b", certs), endpoint)
    sessions.append(b)
    assert all(lk.dst.startswith("tls/") for lk in a.info.links()), [
        lk.dst for lk in a.info.links()
    ]
    got = Heard()
    b.declare_subscriber(f"drho/{ns}/fleet/state", got)
    pub = a.declare_publisher(f"drho/{ns}/fleet/state")

    def delivered():
        pub.put(b"over tls")
        return got.items

    wait_for(delivered, timeout=20, what="a put over TLS")
    assert got.payloads() == {b"over tls"}

    # A client that trusts the router but shows a certificate of another CA is refused by the
    # router (mutual TLS), at the handshake; no retries, so it fails at once.
    with pytest.raises(zenoh.ZError):
        sessions.append(
            open_from(robot_config("a", rogue), endpoint, connect__timeout_ms={"client": 0})
        )


# -- 5. a real run through the ACL router -------------------------------------------------------


def test_world_and_two_agents_run_through_the_acl_router_unchanged(
    procs, port, ns, tmp_path, sessions
):
    """drho-world and two drho-agent processes, each a client logged in under its own name:
    the ACL lets a real run through (clock, odom, liveliness, traj, fleet/state), and each
    agent tracks the other, which only the router could have told it about."""
    import protocol

    users = tmp_path / "users.txt"
    users.write_text("world:w-pw\noperator:o-pw\na:a-pw\nb:b-pw\n")
    router_cfg = copy_with("acl-router.json5", tmp_path, {"/etc/drho/zenoh-users.txt": str(users)})
    endpoint = f"tcp/127.0.0.1:{port}"
    router, _ = start_router(procs, router_cfg, endpoint)

    def client_config(user: str) -> Path:
        d = tmp_path / user
        d.mkdir()
        return copy_with(
            "robot-client.json5",
            d,
            {
                '// transport: { auth: { usrpwd: { user: "a", password: "CHANGE-ME" } } },': (
                    f'transport: {{ auth: {{ usrpwd: {{ user: "{user}", '
                    f'password: "{user[0]}-pw" }} }} }},'
                ),
            },
        )

    flags = ["--namespace", ns, "--mode", "client", "--connect", endpoint]
    world = procs.start(
        "run",
        "empty-swap-2",
        *flags,
        "--zenoh-config",
        str(client_config("world")),
        "--lockstep",
        "--quiet",
        name="world",
    )
    agents = [
        procs.start(
            "run",
            "--robot",
            r,
            "--scenario",
            "empty-swap-2",
            *flags,
            "--zenoh-config",
            str(client_config(r)),
            module="drho_agent",
            name=f"agent-{r}",
        )
        for r in ("a", "b")
    ]

    operator = open_from(
        DEPLOY / "robot-client.json5",
        endpoint,
        transport__auth__usrpwd__user="operator",
        transport__auth__usrpwd__password="o-pw",
    )
    sessions.append(operator)
    tracks: dict[str, int] = {}

    def on_diag(sample) -> None:
        robot = str(sample.key_expr).split("/")[-2]
        d = protocol.decode(protocol.Diag, sample.payload.to_bytes())
        tracks[robot] = max(tracks.get(robot, 0), d.tracks)

    operator.declare_subscriber(f"drho/{ns}/robot/*/diag", on_diag)
    trajs = Heard()
    operator.declare_subscriber(f"drho/{ns}/robot/*/traj", trajs)

    def both_track_the_other():
        for p in (world, *agents):
            if p.poll() is not None:
                pytest.fail(f"a process exited early: {procs.output(p)}")
        return tracks.get("a", 0) >= 1 and tracks.get("b", 0) >= 1

    wait_for(both_track_the_other, timeout=25, what="each agent to track the other robot")
    wait_for(
        lambda: {"a", "b"} <= {k.split("/")[-2] for k in trajs.keys()},
        timeout=10,
        what="both agents' trajectories",
    )
    for p in (*agents, world, router):
        assert procs.stop(p) == 0, procs.output(p)


def test_router_rejects_a_bad_endpoint_and_a_taken_port_with_a_reason(procs, port):
    bad = procs.start("router", "--listen", "nonsense", module="drho_agent", name="bad")
    assert bad.wait(20) == 2
    assert "nonsense" in procs.output(bad)[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    first, _ = start_router(procs, DEPLOY / "router.json5", endpoint, name="first")
    second = procs.start("router", "--listen", endpoint, module="drho_agent", name="second")
    assert second.wait(20) == 1
    assert "cannot open" in procs.output(second)[1]
    assert first.poll() is None  # the first one is unaffected
    assert procs.stop(first, signal.SIGINT) == 0
