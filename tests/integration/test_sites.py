"""A fleet across "hosts" (issue 28): every process in its own network namespace, two sites of
namespaces (``deploy/sites.py``) joined by one link, a Zenoh router per site.

Real processes and real Zenoh sessions throughout: ``drho-world run``, ``drho-agent run``,
``drho-agent router`` and ``drho-world record`` through ``ip netns exec``, and small actor
processes (tests/integration/netns_helpers.py) where a test needs a session of its own on a
host. Needs root; skipped with the reason otherwise. Every namespace is named with a prefix of
its own test and deleted at teardown, after every process started in it was killed.
"""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from deploy import sites
from tests.helpers import REPO, wait_for
from tests.integration.netns_helpers import Actor, ActorError, NetnsProcs, actor_args, wait_lines

pytestmark = pytest.mark.integration

DEPLOY = REPO / "deploy"
CLIENT = DEPLOY / "robot-client.json5"
PEER = DEPLOY / "robot-peer.json5"
ROUTER = DEPLOY / "router.json5"
PORT = 7447  # every host has a stack of its own: the usual port is free on each
SCENARIO = "circle-4"  # r0, r2 swap along x (site a); r1, r3 along y (site b)
SITE_A_ROBOTS, SITE_B_ROBOTS = ("r0", "r2"), ("r1", "r3")


# -- fixtures -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def netns_ok():
    reason = sites.available()
    if reason:
        pytest.skip(f"two-site tests need network namespaces: {reason}")


@pytest.fixture
def nprocs(tmp_path):
    p = NetnsProcs(tmp_path)
    yield p
    p.kill_all()


@pytest.fixture
def layout(netns_ok, nprocs):
    """``make(site_a_hosts, site_b_hosts)`` builds a layout under a prefix of this test's own;
    teardown kills the processes first (a namespace lives on while a process is in it)."""
    made: list[sites.Plan] = []

    def make(site_a, site_b) -> sites.Plan:
        p = sites.plan("t" + uuid.uuid4().hex[:8], site_a, site_b)
        made.append(p)
        sites.up(p)
        return p

    yield make
    nprocs.kill_all()
    for p in made:
        sites.down(p.prefix)
        assert sites.owned(p.prefix, sites.list_netns()) == []


def endpoint(host: sites.Host, scheme: str = "tcp") -> str:
    return f"{scheme}/{host.addr}:{PORT}"


def start_router(nprocs, host, config: Path, name: str, connect: str | None = None):
    args = ["router", "--zenoh-config", str(config), "--listen", endpoint(host, _scheme(config))]
    if connect:
        args += ["--connect", connect]
    proc = nprocs.start_in(host.netns, *args, module="drho_agent", name=name)
    if not wait_lines(nprocs.tmp / f"{name}.out", "listening on", timeout=30):
        pytest.fail(f"router {name} did not start: {nprocs.output(proc)}")
    return proc


def _scheme(config: Path) -> str:
    return "tls" if "tls" in config.name else "tcp"


def client_flags(ns: str, router: sites.Host) -> list[str]:
    return [
        "--namespace",
        ns,
        "--mode",
        "client",
        "--zenoh-config",
        str(CLIENT),
        "--connect",
        endpoint(router),
    ]


# -- 1. the layout itself (pure; no root needed) ------------------------------------------------


def test_the_plan_names_only_namespaces_of_its_own_prefix():
    p = sites.plan("tplan", ["world", "router"], ["router", "c"])
    assert p.host("a-router").addr == "10.77.1.11" and p.host("b-router").addr == "10.77.2.10"
    assert p.host("world").netns == "tplan-a-world"
    with pytest.raises(sites.SitesError, match="ambiguous"):
        p.host("router")
    own = set(p.namespaces)
    assert set(sites.owned("tplan", [*own, "tplan2-a-gw", "tplan-a-x-gw", "other"])) == own
    for cmd in sites.up_commands(p):
        # every command targets a namespace of the plan, so the host's network is never touched
        named = [cmd[i + 1] for i, w in enumerate(cmd[:-1]) if w in ("-n", "netns")]
        if cmd[:2] == ["netns", "add"]:
            named = [cmd[2]]
        assert named and set(named) <= own, cmd
    for bad in (("Bad", ["a"], ["b"]), ("t", [], ["b"]), ("t", ["a", "a"], ["b"])):
        with pytest.raises(sites.SitesError):
            sites.plan(*bad)
    assert sites.owned("drho", ["drho-a-a-gw", "drho-a-gw"]) == ["drho-a-gw"]  # no nesting


def test_the_cli_refuses_bad_input_without_a_traceback():
    for args in (["up", "--prefix", "Bad!"], ["up", "--site-a", "x,x"], ["exec", "--prefix", "t"]):
        r = subprocess.run(
            [sys.executable, "-m", "deploy.sites", *args],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert r.returncode == 2, (args, r.stderr)
        assert "Traceback" not in r.stderr and r.stderr.strip(), (args, r.stderr)


def test_a_failed_build_leaves_nothing_and_a_used_prefix_is_refused(netns_ok, monkeypatch):
    p = sites.plan("t" + uuid.uuid4().hex[:8], ["x"], ["y"])
    real = sites.up_commands
    broken = [*real(p)[:-1], ["-n", p.sites[0].netns, "link", "set", "nonexistent0", "up"]]
    monkeypatch.setattr(sites, "up_commands", lambda _: broken)
    with pytest.raises(sites.SitesError, match="nonexistent0"):
        sites.up(p)
    assert sites.owned(p.prefix, sites.list_netns()) == []
    monkeypatch.setattr(sites, "up_commands", real)
    with sites.sites(p):
        with pytest.raises(sites.SitesError, match="already exist"):
            sites.up(sites.plan(p.prefix, ["other"], ["y"]))
        assert len(sites.owned(p.prefix, sites.list_netns())) == len(p.namespaces)
    assert sites.owned(p.prefix, sites.list_netns()) == []


# -- 2. a fleet in two sites --------------------------------------------------------------------


def expected_keys(robots) -> set[str]:
    per_robot = ("odom", "scan", "traj", "diag", "goal_ack")
    return {"clock", "fleet/state", "world/map", "world/truth", "world/events"} | {
        f"robot/{r}/{leaf}" for r in robots for leaf in per_robot
    }


def test_a_fleet_across_two_sites_succeeds_and_the_remote_recorder_holds_every_key(
    layout, nprocs, ns, tmp_path
):
    from drho_world.recording.mcap_io import RunFile
    from drho_world.recording.report import inspect_file

    p = layout(["world", "router", *SITE_A_ROBOTS], ["router", *SITE_B_ROBOTS, "recorder"])
    ra, rb = p.host("a-router"), p.host("b-router")
    routers = [
        start_router(nprocs, ra, ROUTER, "router-a"),
        start_router(nprocs, rb, ROUTER, "router-b", connect=endpoint(ra)),
    ]
    mcap = tmp_path / "run.mcap"
    recorder = nprocs.start_in(
        p.host("recorder").netns,
        "record",
        "--out",
        str(mcap),
        "--quiet",
        *client_flags(ns, rb),
        name="recorder",
    )
    # Its subscription is declared right after its session opens: wait until router b saw it.
    assert wait_lines(tmp_path / "router-b.err", f"from tcp/{p.host('recorder').addr}"), (
        nprocs.output(recorder)
    )
    time.sleep(0.5)
    world = nprocs.start_in(
        p.host("world").netns,
        "run",
        SCENARIO,
        "--lockstep",
        "--rtf",
        "0",
        "--stop-when-reached",
        "--quiet",
        *client_flags(ns, ra),
        name="world",
    )
    agents = [
        nprocs.start_in(
            p.host(r).netns,
            "run",
            "--robot",
            r,
            "--scenario",
            SCENARIO,
            *client_flags(ns, ra if r in SITE_A_ROBOTS else rb),
            module="drho_agent",
            name=f"agent-{r}",
        )
        for r in (*SITE_A_ROBOTS, *SITE_B_ROBOTS)
    ]
    try:
        rc = world.wait(150)
    except subprocess.TimeoutExpired:
        pytest.fail(f"the world did not finish: {nprocs.output(world)}")
    for proc in agents:
        assert proc.poll() is None, nprocs.output(proc)  # no agent died on the way
        assert nprocs.stop(proc) == 0, nprocs.output(proc)
    assert nprocs.stop(recorder, signal.SIGINT) == 0, nprocs.output(recorder)
    for proc in routers:
        assert nprocs.stop(proc) == 0, nprocs.output(proc)
    out, err = nprocs.output(world)
    assert rc == 0, (out, err)

    report = inspect_file(str(mcap))
    context = f"world stderr:\n{err[-2000:]}"
    assert report["robots"] == 4 and report["reached"] == 4, (report, context)
    assert report["collisions"] == {"robot_robot": 0, "robot_obstacle": 0}, context
    assert report["min_clearance_m"] > 0 and report["plan"]["cycles"] > 0, context
    keys = set(report["messages"])
    assert expected_keys(SITE_A_ROBOTS + SITE_B_ROBOTS) <= keys, sorted(keys)
    # Both sites' robots were heard across the link: every robot's trajectory is in a file
    # written in site b, and site a's agents tracked site b's robots (fleet/state crossed).
    tracks: dict[str, int] = {}
    for m in RunFile(str(mcap)).messages({f"robot/{r}/diag" for r in SITE_A_ROBOTS}):
        tracks[m.key] = max(tracks.get(m.key, 0), m.decode().tracks)
    assert all(n >= 2 for n in tracks.values()) and len(tracks) == 2, tracks
    print(
        f"\ntwo-site fleet {SCENARIO}: makespan {report['makespan_s']} s, "
        f"min clearance {report['min_clearance_m']} m, {sum(report['messages'].values())} msgs"
    )


# -- 3. latency of fleet/state at the recorder --------------------------------------------------


def _latencies_ms(mcap: Path, epoch_ns: int) -> np.ndarray:
    from drho_world.recording.mcap_io import RunFile

    lat = [
        (m.log_time_ns - epoch_ns - m.publish_time_ns) / 1e6
        for m in RunFile(str(mcap)).messages({"fleet/state"})
    ]
    return np.asarray(lat)


def test_fleet_state_latency_at_the_recorder_across_the_routers_and_on_loopback(
    layout, nprocs, tmp_path
):
    """Wall time from put to the recorder's callback, three ways: across both routers and the
    link, through one router, and peer to peer on loopback (the one-machine layout). Printed,
    not asserted on: the machine is shared."""
    p = layout(["router", "pub"], ["router", "pub", "recorder"])
    ra, rb, rec = p.host("a-router"), p.host("b-router"), p.host("recorder")
    start_router(nprocs, ra, ROUTER, "router-a")
    start_router(nprocs, rb, ROUTER, "router-b", connect=endpoint(ra))
    loop = "tcp/127.0.0.1:7450"
    rounds = {
        "two routers (site a -> site b)": (p.host("a-pub"), endpoint(ra), None),
        "one router (site b)": (p.host("b-pub"), endpoint(rb), None),
        "loopback, peer to peer": (rec, None, loop),
    }
    results = {}
    for i, (label, (host, router_ep, listen)) in enumerate(rounds.items()):
        ns = f"tlat{uuid.uuid4().hex[:8]}"
        if router_ep:
            pub = Actor(nprocs, host.netns, f"pub{i}", *actor_args(CLIENT, router_ep))
            rec_net = client_flags(ns, rb)
        else:  # the default layout: the recorder a peer of a local hub
            pub = Actor(
                nprocs, host.netns, f"pub{i}", *actor_args(PEER, [], listen=[listen], mode="peer")
            )
            rec_net = ["--namespace", ns, "--connect", listen]
        mcap = tmp_path / f"lat{i}.mcap"
        recorder = nprocs.start_in(
            rec.netns, "record", "--out", str(mcap), "--quiet", *rec_net, name=f"rec{i}"
        )
        pub.call("pub", id="p", key=f"drho/{ns}/fleet/state")
        wait_for(lambda pub=pub: pub.call("matching", id="p")["matching"], 30, what="recorder")
        epoch_ns = time.time_ns()
        pub.call("stamps", id="p", epoch_ns=epoch_ns, rate_hz=100, n=300, timeout=30)
        time.sleep(0.5)
        assert nprocs.stop(recorder, signal.SIGINT) == 0, nprocs.output(recorder)
        pub.close()
        lat = _latencies_ms(mcap, epoch_ns)
        assert len(lat) >= 290, (label, len(lat))  # best effort, but nothing should be lost
        assert np.all(lat > 0), label  # one clock for every namespace: causality holds
        results[label] = np.percentile(lat, [50, 95, 99])
    print("\nfleet/state latency at the recorder, ms (p50 / p95 / p99), 300 puts at 100 Hz:")
    for label, (p50, p95, p99) in results.items():
        print(f"  {label:<32} {p50:6.2f} / {p95:6.2f} / {p99:6.2f}")


# -- 4. a router dies mid-run and comes back ----------------------------------------------------


def _speeds_after(mcap: Path, names, wall_from_ns: int, wall_to_ns: int):
    """``(sim t, {robot: speed})`` of every world/truth between two wall times (log times)."""
    from drho_world.recording.mcap_io import RunFile

    out = []
    for m in RunFile(str(mcap)).messages({"world/truth"}):
        if wall_from_ns <= m.log_time_ns <= wall_to_ns:
            t = m.decode()
            idx = {n: list(t.names).index(n) for n in names}
            out.append((t.stamp, {n: float(np.linalg.norm(t.v[i])) for n, i in idx.items()}))
    return out


def test_site_b_router_dies_its_robots_brake_and_rejoin_when_it_returns(
    layout, nprocs, ns, tmp_path
):
    from drho_world.recording.report import inspect_file

    p = layout(["world", "router", "obs", *SITE_A_ROBOTS], ["router", *SITE_B_ROBOTS])
    ra, rb = p.host("a-router"), p.host("b-router")
    start_router(nprocs, ra, ROUTER, "router-a")
    router_b = start_router(nprocs, rb, ROUTER, "router-b", connect=endpoint(ra))
    mcap = tmp_path / "run.mcap"  # recorded by the world itself, in site a: no gap
    world = nprocs.start_in(
        p.host("world").netns,
        "run",
        SCENARIO,
        "--lockstep",
        "--rtf",
        "1",  # sim time at most wall time: the outage lasts seconds of sim, not minutes
        "--stop-when-reached",
        "--quiet",
        "--record",
        str(mcap),
        *client_flags(ns, ra),
        name="world",
    )
    agents = {
        r: nprocs.start_in(
            p.host(r).netns,
            "run",
            "--robot",
            r,
            "--scenario",
            SCENARIO,
            *client_flags(ns, ra if r in SITE_A_ROBOTS else rb),
            module="drho_agent",
            name=f"agent-{r}",
        )
        for r in (*SITE_A_ROBOTS, *SITE_B_ROBOTS)
    }
    obs = Actor(nprocs, p.host("obs").netns, "obs", *actor_args(CLIENT, endpoint(ra)))
    obs.call("sub", id="clock", key=f"drho/{ns}/clock")

    def sim_t() -> float:
        from protocol import Clock, decode

        n, last = obs.count("clock")
        if world.poll() is not None:
            pytest.fail(f"the world ended early: {nprocs.output(world)}")
        return decode(Clock, last).stamp if last else 0.0

    wait_for(lambda: sim_t() > 1.5, 90, interval=0.1, what="the robots to be on their way")
    kill_ns = time.time_ns()
    nprocs.stop(router_b, signal.SIGKILL)
    t_kill = sim_t()
    for r in SITE_B_ROBOTS:  # each agent notices on its own, after its lost timeout (1 s)
        assert wait_lines(tmp_path / f"agent-{r}.err", "braking and waiting", timeout=15), r
    time.sleep(2.0)  # the outage: site a goes on alone
    restart_ns = time.time_ns()
    t_restart = sim_t()
    router_b = start_router(nprocs, rb, ROUTER, "router-b2", connect=endpoint(ra))
    back_wall = time.monotonic()
    for r in SITE_B_ROBOTS:  # the same agent processes rejoin: the world sees their tokens again
        assert wait_lines(tmp_path / "world.err", f"agent {r} up", count=2, timeout=30), (
            nprocs.output(world)
        )
    rejoin_s = time.monotonic() - back_wall  # the clients' reconnect backoff, mostly
    try:
        rc = world.wait(120)
    except subprocess.TimeoutExpired:
        pytest.fail(f"the world did not finish after the rejoin: {nprocs.output(world)}")
    for r, proc in agents.items():
        assert proc.poll() is None, (r, nprocs.output(proc))  # never restarted, never died
        assert nprocs.stop(proc) == 0, nprocs.output(proc)
    obs.close()
    out, err = nprocs.output(world)
    assert rc == 0, (out, err)

    report = inspect_file(str(mcap))
    assert report["reached"] == 4, (report, err[-2000:])
    assert report["collisions"] == {"robot_robot": 0, "robot_obstacle": 0}, err[-2000:]
    # Site b's robots stood still during the outage once braked (a disc stops from 1 m/s in
    # 0.5 s; the world brakes a robot whose agent's token vanished at once, and the agent
    # itself after its lost timeout).
    during = _speeds_after(mcap, SITE_B_ROBOTS, kill_ns, restart_ns)
    assert during, "no ground truth recorded during the outage"
    braked = [v for t, v in during if t >= t_kill + 1.0]
    assert braked and all(s < 0.05 for v in braked for s in v.values()), during[-3:]
    for r in SITE_B_ROBOTS:  # the world saw each agent go (its token vanished with the link)
        assert f"agent {r} gone" in err, err[-2000:]
    before = _speeds_after(mcap, SITE_B_ROBOTS, kill_ns - 300_000_000, kill_ns)
    speeds = {k: round(s, 2) for k, s in before[-1][1].items()} if before else "?"
    stopped = next(t for t, v in during if all(s < 0.05 for s in v.values()))
    print(
        f"\nrouter b killed at sim {t_kill:.2f} s, site b robots at {speeds} m/s; "
        f"both stopped by sim {stopped:.2f} s ({stopped - t_kill:.2f} s after); router back at "
        f"sim {t_restart:.2f} s, agents rejoined {rejoin_s:.1f} s (wall) later; "
        f"makespan {report['makespan_s']} s, "
        f"min clearance {report['min_clearance_m']} m, no contacts"
    )


def test_peers_keep_fleet_state_flowing_in_a_site_whose_router_is_down(layout, nprocs, ns):
    """Three robots of site b as peers (robot-peer.json5) and one as a client: with the router
    killed, the peers still hear each other over the links the router's gossip made, the
    client hears nothing."""
    p = layout(["router"], ["router", "p1", "p2", "p3", "c1"])
    rb = p.host("b-router")
    router = start_router(nprocs, rb, ROUTER, "router-b")
    key = f"drho/{ns}/fleet/state"
    peers = {}
    for name in ("p1", "p2", "p3"):
        h = p.host(name)
        # Listen on the host's own address: a wildcard would also advertise 127.0.0.1, which
        # names another stack in every other namespace.
        peers[name] = Actor(
            nprocs, h.netns, name, *actor_args(PEER, endpoint(rb), listen=[f"tcp/{h.addr}:0"])
        )
    client = Actor(nprocs, p.host("c1").netns, "c1", *actor_args(CLIENT, endpoint(rb)))
    for a in (*peers.values(), client):
        a.call("sub", id="s", key=key, remote=True)
        a.call("pub", id="p", key=key)

    def round_heard(tag: str) -> bool:
        for name, a in peers.items():
            a.put("p", f"{tag}:{name}".encode())
        return all(
            {f"{tag}:{o}".encode() for o in peers if o != name} <= {pl for _, pl, _ in a.heard("s")}
            for name, a in peers.items()
        )

    wait_for(lambda: round_heard("up"), 30, interval=0.1, what="the peers to hear each other")
    assert client.heard("s"), "the client heard nothing while the router was up"
    for a in peers.values():
        assert len(a.call("info")["peers"]) >= 2  # direct links to the other two
    nprocs.stop(router, signal.SIGKILL)
    n_client = len(client.heard("s"))
    wait_for(lambda: round_heard("down"), 15, interval=0.1, what="fleet/state with no router")
    time.sleep(0.5)
    got = [pl for _, pl, _ in client.heard("s")[n_client:]]
    assert not any(pl.startswith(b"down:") for pl in got), got  # a client's one link is gone
    for a in (*peers.values(), client):
        a.close()


# -- 5. mutual TLS between and within sites -----------------------------------------------------


def make_certs(out: Path, san: str, *clients: str) -> None:
    subprocess.run(
        ["bash", str(DEPLOY / "tls" / "make-certs.sh"), str(out), san, *clients],
        check=True,
        capture_output=True,
        timeout=60,
    )


def copy_with(name: str, out: Path, replace: dict[str, str]) -> Path:
    text = (DEPLOY / name).read_text()
    for old, new in replace.items():
        assert old in text, f"{name} no longer contains {old!r}"
        text = text.replace(old, new)
    out.mkdir(parents=True, exist_ok=True)
    path = out / name
    path.write_text(text)
    return path


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed")
def test_mutual_tls_on_the_link_and_the_robots_and_a_stranger_is_refused(
    layout, nprocs, ns, tmp_path
):
    p = layout(["router", "a"], ["router", "c", "x"])
    ra, rb = p.host("a-router"), p.host("b-router")
    certs, rogue = tmp_path / "certs", tmp_path / "rogue"
    # One router certificate naming both routers' addresses (each verifies the name it dials).
    make_certs(certs, f"IP:{ra.addr},IP:{rb.addr}", "a", "c")
    make_certs(rogue, f"IP:{ra.addr},IP:{rb.addr}", "a")
    router_cfg = copy_with("router-tls.json5", tmp_path / "r", {"/etc/drho/tls/": f"{certs}/"})
    start_router(nprocs, ra, router_cfg, "router-a")
    start_router(nprocs, rb, router_cfg, "router-b", connect=endpoint(ra, "tls"))
    # The inter-site link is a TLS link router b opened (router a logs where it came from).
    assert wait_lines(tmp_path / "router-a.err", f"connected from tls/{rb.addr}:"), (
        tmp_path / "router-a.err"
    ).read_text()

    def robot_cfg(name: str, cert_dir: Path) -> Path:
        return copy_with(
            "robot-tls.json5",
            tmp_path / f"{name}-{cert_dir.name}",
            {
                "/etc/drho/tls/ca.pem": str(certs / "ca.pem"),
                "/etc/drho/tls/robot.pem": str(cert_dir / f"{name}.pem"),
                "/etc/drho/tls/robot.key": str(cert_dir / f"{name}.key"),
            },
        )

    fast = {"connect__timeout_ms": {"client": 0}}  # fail at the refusal, no retries
    a = Actor(
        nprocs, p.host("a").netns, "a", *actor_args(robot_cfg("a", certs), endpoint(ra, "tls"))
    )
    c = Actor(
        nprocs, p.host("c").netns, "c", *actor_args(robot_cfg("c", certs), endpoint(rb, "tls"))
    )
    for x in (a, c):
        links = x.call("info")["links"]
        assert links and all(lk.startswith("tls/") for lk in links), links
    a.call("sub", id="s", key=f"drho/{ns}/fleet/state")
    c.call("pub", id="p", key=f"drho/{ns}/fleet/state")

    def crossed() -> bool:  # c (site b) -> router b -> TLS link -> router a -> a (site a)
        c.put("p", b"over tls")
        return bool(a.heard("s"))

    wait_for(crossed, 30, interval=0.1, what="a put across the TLS link")

    # Strangers in site b, dialling either router: a certificate of another CA, no certificate
    # at all, plain tcp to the TLS port. All refused at the handshake.
    no_cert = copy_with(
        "robot-tls.json5",
        tmp_path / "nocert",
        {
            "/etc/drho/tls/ca.pem": str(certs / "ca.pem"),
            "enable_mtls: true": "enable_mtls: false",
            'connect_certificate: "/etc/drho/tls/robot.pem",': "",
            'connect_private_key: "/etc/drho/tls/robot.key",': "",
        },
    )
    strangers = {
        "rogue-ca": (robot_cfg("a", rogue), "tls"),
        "no-cert": (no_cert, "tls"),
        "plain-tcp": (CLIENT, "tcp"),
    }
    for label, (cfg, scheme) in strangers.items():
        for router in (ra, rb):
            ep = endpoint(router, scheme)
            with pytest.raises(ActorError):
                Actor(
                    nprocs,
                    p.host("x").netns,
                    f"{label}-{router.site}",
                    *actor_args(cfg, ep, **fast),
                )
    assert a.heard("s") and all(pl == b"over tls" for _, pl, _ in a.heard("s"))
    for x in (a, c):
        x.close()


# -- 6. access control across the link ----------------------------------------------------------


def test_acl_a_robots_credentials_allow_only_its_own_keys_from_another_site(
    layout, nprocs, ns, tmp_path
):
    """Router a enforces acl-router.json5. An impostor in site b dials it across the link:
    with robot a's login it cannot put b's trajectory, b's goal or the clock, nor hear b's
    scans; with the operator's login it cannot put fleet/state; without a login, or with a
    wrong password, it is not admitted at all."""
    p = layout(["router", "world", "b"], ["router", "imp", "op"])
    ra = p.host("a-router")
    users = tmp_path / "users.txt"
    users.write_text("world:w-pw\noperator:o-pw\na:a-pw\nb:b-pw\n")
    users.chmod(0o600)
    acl = copy_with("acl-router.json5", tmp_path / "r", {"/etc/drho/zenoh-users.txt": str(users)})
    start_router(nprocs, ra, acl, "router-a")
    ep = endpoint(ra)

    def login(host: str, name: str, user: str | None, password: str | None = None) -> Actor:
        extra = {}
        if user:
            extra = {
                "transport__auth__usrpwd__user": user,
                "transport__auth__usrpwd__password": password or f"{user[0]}-pw",
            }
        return Actor(
            nprocs,
            p.host(host).netns,
            name,
            *actor_args(CLIENT, ep, connect__timeout_ms={"client": 0}, **extra),
        )

    k = f"drho/{ns}"
    world = login("world", "world", "world")
    b = login("b", "b", "b")
    imp = login("imp", "imp", "a")  # robot a's own credentials, used from another site
    op = login("op", "op", "operator")
    for user, password in ((None, None), ("a", "wrong"), ("nobody", "x")):
        with pytest.raises(ActorError):
            login("op", f"refused-{user}", user, password)

    world.call("sub", id="traj", key=f"{k}/robot/*/traj")
    world.call("sub", id="state", key=f"{k}/fleet/state")
    for key in ("goal", "scan"):
        b.call("sub", id=key, key=f"{k}/robot/b/{key}")
    b.call("sub", id="clock", key=f"{k}/clock")
    b.call("sub", id="state", key=f"{k}/fleet/state")
    imp.call("sub", id="scan", key=f"{k}/robot/b/scan")  # denied at the router
    imp.call("sub", id="clock", key=f"{k}/clock")  # allowed: declared after, handled after
    for key in ("clock", "robot/b/scan"):
        world.call("pub", id=key, key=f"{k}/{key}")
    denied = {"robot/b/traj": imp, "robot/b/goal": imp, "clock": imp}
    for key, who in denied.items():
        who.call("pub", id=f"bad-{key}", key=f"{k}/{key}")
    imp.call("pub", id="own-traj", key=f"{k}/robot/a/traj")
    imp.call("pub", id="state", key=f"{k}/fleet/state")
    op.call("pub", id="bad-state", key=f"{k}/fleet/state")
    op.call("pub", id="bad-clock", key=f"{k}/clock")
    op.call("pub", id="goal", key=f"{k}/robot/b/goal")
    # A client sends only while it knows of a matching subscriber: once these match, every put
    # below really leaves the impostor and is dropped (or not) by the router.
    wait_for(
        lambda: (
            all(
                imp.call("matching", id=i)["matching"]
                for i in ("bad-robot/b/traj", "bad-robot/b/goal", "bad-clock", "own-traj", "state")
            )
            and all(op.call("matching", id=i)["matching"] for i in ("bad-state", "goal"))
        ),
        30,
        what="the publishers to see their subscribers",
    )

    def allowed_arrived() -> bool:
        for key in denied:  # denied first, then allowed puts on the same link
            imp.put(f"bad-{key}", b"spoof")
        op.put("bad-state", b"op-state")
        op.put("bad-clock", b"op-clock")
        imp.put("own-traj", b"own")
        imp.put("state", b"a-state")
        op.put("goal", b"op-goal")
        world.put("clock", b"clock")
        world.put("robot/b/scan", b"scan")
        return all(
            x.count(s)[0] > 0
            for x, s in ((world, "traj"), (b, "state"), (b, "goal"), (b, "scan"), (imp, "clock"))
        )

    wait_for(allowed_arrived, 30, interval=0.1, what="the allowed messages")
    time.sleep(0.3)
    allowed_arrived()  # one more round after the first arrivals
    time.sleep(0.5)
    payloads = {
        name: {pl for _, pl, _ in x.heard(s)}
        for name, (x, s) in {
            "world traj": (world, "traj"),
            "world state": (world, "state"),
            "b goal": (b, "goal"),
            "b clock": (b, "clock"),
            "b state": (b, "state"),
            "b scan": (b, "scan"),
            "imp scan": (imp, "scan"),
        }.items()
    }
    assert payloads["world traj"] == {b"own"}, payloads  # not b's spoofed trajectory
    assert {k for k, _, _ in world.heard("traj")} == {f"{k}/robot/a/traj"}
    assert payloads["b goal"] == {b"op-goal"}, payloads  # the impostor cannot steer b
    assert payloads["b clock"] == {b"clock"}, payloads  # nor fake time (neither can op)
    assert payloads["b scan"] == {b"scan"} and payloads["imp scan"] == set(), payloads
    # fleet/state is anonymous: any robot login may put it (a's did), the operator's may not.
    assert payloads["b state"] == payloads["world state"] == {b"a-state"}, payloads
    for x in (world, b, imp, op):
        x.close()


def test_a_site_router_without_the_acl_passes_on_what_its_own_clients_put(
    layout, nprocs, ns, tmp_path
):
    """The limit of one ACL router: router b logs in to router a as a trusted "routers"
    subject, so what b admits, a forwards. An impostor that router b admits (its own user,
    no ACL on b) gets a spoofed robot/b/traj to the world in site a. Every router that admits
    robots must run the ACL itself."""
    p = layout(["router", "world"], ["router", "imp"])
    ra, rb = p.host("a-router"), p.host("b-router")
    users = tmp_path / "users.txt"
    users.write_text("world:w-pw\nrouter-site-b:rb-pw\na:a-pw\nb:b-pw\n")
    b_users = tmp_path / "b-users.txt"
    b_users.write_text("imp:imp-pw\n")
    acl = copy_with("acl-router.json5", tmp_path / "a", {"/etc/drho/zenoh-users.txt": str(users)})
    plain_b = copy_with(
        "router.json5",
        tmp_path / "b",
        {
            "link: {": (
                f'auth: {{ usrpwd: {{ user: "router-site-b", password: "rb-pw", '
                f'dictionary_file: "{b_users}" }} }},\n    link: {{'
            )
        },
    )
    start_router(nprocs, ra, acl, "router-a")
    start_router(nprocs, rb, plain_b, "router-b", connect=endpoint(ra))

    def login(host, user, password, router):
        return Actor(
            nprocs,
            p.host(host).netns,
            host,
            *actor_args(
                CLIENT,
                endpoint(router),
                transport__auth__usrpwd__user=user,
                transport__auth__usrpwd__password=password,
            ),
        )

    world = login("world", "world", "w-pw", ra)
    world.call("sub", id="traj", key=f"drho/{ns}/robot/*/traj")
    imp = login("imp", "imp", "imp-pw", rb)
    imp.call("pub", id="spoof", key=f"drho/{ns}/robot/b/traj")

    def spoofed() -> bool:
        imp.put("spoof", b"spoof")
        return bool(world.heard("traj"))

    wait_for(spoofed, 30, interval=0.1, what="the spoof laundered through router b")
    assert {k for k, _, _ in world.heard("traj")} == {f"drho/{ns}/robot/b/traj"}
    for x in (world, imp):
        x.close()


def test_a_cut_link_stalls_the_sites_and_a_mended_one_carries_on_unchanged(layout, nprocs, ns):
    """The inter-site link going down is not a router dying: nothing closes, the routers only
    stop hearing each other. Mended within the lease (10 s), the same sessions carry on."""
    p = layout(["router", "a"], ["router", "c"])
    ra, rb = p.host("a-router"), p.host("b-router")
    start_router(nprocs, ra, ROUTER, "router-a")
    start_router(nprocs, rb, ROUTER, "router-b", connect=endpoint(ra))
    a = Actor(nprocs, p.host("a").netns, "a", *actor_args(CLIENT, endpoint(ra)))
    c = Actor(nprocs, p.host("c").netns, "c", *actor_args(CLIENT, endpoint(rb)))
    a.call("sub", id="s", key=f"drho/{ns}/fleet/state")
    c.call("pub", id="p", key=f"drho/{ns}/fleet/state")

    def heard(tag: bytes) -> bool:
        c.put("p", tag)
        return any(pl == tag for _, pl, _ in a.heard("s"))

    wait_for(lambda: heard(b"before"), 30, interval=0.1, what="the link to carry a put")
    for cmd in sites.link_commands(p.prefix, "down"):
        sites.run_ip(cmd)
    t_end = time.monotonic() + 2.0
    while time.monotonic() < t_end:
        assert not heard(b"cut"), "a put crossed a cut link"
        time.sleep(0.1)
    for cmd in sites.link_commands(p.prefix, "up"):
        sites.run_ip(cmd)
    # TCP retransmits what was queued; nothing reconnects, so nothing was lost either
    wait_for(lambda: heard(b"after"), 15, interval=0.1, what="the mended link to carry a put")
    assert b"cut" in {pl for _, pl, _ in a.heard("s")}  # queued during the cut, then delivered
    assert "disconnected" not in (nprocs.tmp / "router-a.err").read_text()
    for x in (a, c):
        x.close()
