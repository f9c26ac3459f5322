"""Two "sites" of hosts on one Linux box: a network namespace per host, joined into two subnets.

    python -m deploy.sites up   [--prefix P] [--site-a HOSTS] [--site-b HOSTS] [--json]
    python -m deploy.sites show [--prefix P] [--json]
    python -m deploy.sites exec [--prefix P] HOST -- COMMAND...
    python -m deploy.sites link [--prefix P] down|up
    python -m deploy.sites down [--prefix P]

Each host is a namespace ``<P>-<site>-<host>`` with one interface ``eth0`` on its site's subnet;
each site has a gateway namespace ``<P>-<site>-gw`` holding the site's bridge and IP routing, and
the two gateways are joined by one veth pair, the inter-site link::

    site a  10.77.1.0/24                                   site b  10.77.2.0/24
    P-a-world  10.77.1.10 ─┐                                      ┌─ P-b-router 10.77.2.10
    P-a-router 10.77.1.11 ─┼─ br0 [P-a-gw] ═ wan0 ═ [P-b-gw] br0 ─┼─ P-b-c      10.77.2.11
    P-a-a      10.77.1.12 ─┘  10.77.1.1               10.77.2.1   └─ ...
                              wan0: 10.77.0.1/30 <-> 10.77.0.2/30

Needs root (CAP_NET_ADMIN and /run/netns). Every veth is created directly inside the namespaces
it joins, so the host's own interfaces are never touched. Namespaces are isolated stacks, so
the same addresses serve every prefix: parallel users only need different prefixes. ``down``
deletes every namespace ``<P>-<site>-<host>``, which removes the links inside them too; ``up``
refuses a prefix that has namespaces already (one layout per prefix).

The layout (names, addresses, routes, the ``ip`` commands) is computed by pure functions
(``plan``, ``up_commands``, ``link_commands``); only ``run_ip``, ``up``, ``down`` and the CLI
run anything.
"""

from __future__ import annotations

import argparse
import contextlib
import ipaddress
import json
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass

DEFAULT_PREFIX = "drho"
DEFAULT_SITE_A = ("world", "router", "a", "b")
DEFAULT_SITE_B = ("router", "c", "d", "recorder")
SITES = ("a", "b")
HOST_IF = "eth0"
BRIDGE = "br0"
UPLINK = "wan0"
# 10.77.0.0/30 is the inter-site link; site i (1-based) is 10.77.i.0/24, hosts from .10.
LINK_NET = ipaddress.ip_network("10.77.0.0/30")
FIRST_HOST = 10
MAX_HOSTS_PER_SITE = 200

_PREFIX = re.compile(r"^[a-z][a-z0-9-]{0,23}$")
# A host name becomes part of a namespace and of an interface name (h-<host>, at most 15).
_HOST = re.compile(r"^[a-z0-9]{1,12}$")


class SitesError(Exception):
    """A bad layout request or an ``ip`` command that failed; the message says which."""


@dataclass(frozen=True)
class Host:
    name: str  # within its site, e.g. "router"
    site: str  # "a" or "b"
    netns: str
    addr: str  # "10.77.1.10"
    prefixlen: int
    gateway: str

    @property
    def label(self) -> str:
        """``<site>-<name>``: unique across the layout (both sites may have a "router")."""
        return f"{self.site}-{self.name}"


@dataclass(frozen=True)
class Site:
    name: str
    netns: str  # the gateway namespace
    subnet: str  # "10.77.1.0/24"
    gateway: str  # the bridge's address, the hosts' default route
    uplink_addr: str  # this gateway's end of the inter-site link
    hosts: tuple[Host, ...]


@dataclass(frozen=True)
class Plan:
    prefix: str
    sites: tuple[Site, ...]

    @property
    def hosts(self) -> tuple[Host, ...]:
        return tuple(h for s in self.sites for h in s.hosts)

    @property
    def namespaces(self) -> tuple[str, ...]:
        return tuple(s.netns for s in self.sites) + tuple(h.netns for h in self.hosts)

    def host(self, ref: str) -> Host:
        """The host named ``<site>-<name>``, or ``<name>`` when only one site has it."""
        found = [h for h in self.hosts if ref in (h.label, h.name)]
        if len(found) != 1:
            labels = ", ".join(h.label for h in self.hosts)
            what = "ambiguous" if found else "no such host"
            raise SitesError(f"{what}: {ref!r} (hosts: {labels})")
        return found[0]

    def to_json(self) -> dict:
        return {
            "prefix": self.prefix,
            "link": {s.name: s.uplink_addr for s in self.sites},
            "sites": {
                s.name: {
                    "gateway_netns": s.netns,
                    "subnet": s.subnet,
                    "gateway": s.gateway,
                    "hosts": {h.name: {"netns": h.netns, "addr": h.addr} for h in s.hosts},
                }
                for s in self.sites
            },
        }


# -- the layout (pure) ---------------------------------------------------------------------------


def check_prefix(prefix: str) -> str:
    if not isinstance(prefix, str) or not _PREFIX.match(prefix):
        raise SitesError(
            f"prefix: expected a lower-case letter then up to 23 of [a-z0-9-], got {prefix!r}"
        )
    return prefix


def plan(
    prefix: str = DEFAULT_PREFIX,
    site_a: tuple[str, ...] | list[str] = DEFAULT_SITE_A,
    site_b: tuple[str, ...] | list[str] = DEFAULT_SITE_B,
) -> Plan:
    """Names and addresses of a two-site layout; raises SitesError on a bad name or count."""
    check_prefix(prefix)
    link = list(LINK_NET.hosts())
    sites = []
    for i, (site, names) in enumerate(zip(SITES, (site_a, site_b), strict=True), start=1):
        names = list(names)
        if not names:
            raise SitesError(f"site {site}: needs at least one host")
        if len(names) > MAX_HOSTS_PER_SITE:
            raise SitesError(f"site {site}: at most {MAX_HOSTS_PER_SITE} hosts, got {len(names)}")
        for n in names:
            if not isinstance(n, str) or not _HOST.match(n) or n == "gw":
                raise SitesError(f"site {site}: bad host name {n!r} (1-12 of [a-z0-9], not 'gw')")
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise SitesError(f"site {site}: host names given twice: {', '.join(dup)}")
        net = ipaddress.ip_network(f"10.77.{i}.0/24")
        gw = str(net.network_address + 1)
        hosts = tuple(
            Host(
                name=n,
                site=site,
                netns=f"{prefix}-{site}-{n}",
                addr=str(net.network_address + FIRST_HOST + k),
                prefixlen=net.prefixlen,
                gateway=gw,
            )
            for k, n in enumerate(names)
        )
        sites.append(
            Site(
                name=site,
                netns=f"{prefix}-{site}-gw",
                subnet=str(net),
                gateway=gw,
                uplink_addr=str(link[i - 1]),
                hosts=hosts,
            )
        )
    return Plan(prefix, tuple(sites))


def up_commands(p: Plan) -> list[list[str]]:
    """The ``ip`` argument lists (without ``ip`` itself) that build ``p``, in order.

    Every command names a namespace of ``p`` (``-n NS`` or ``netns NS``), so none can change
    the host's own network.
    """
    cmds: list[list[str]] = [["netns", "add", ns] for ns in p.namespaces]
    cmds += [["-n", ns, "link", "set", "lo", "up"] for ns in p.namespaces]
    for s in p.sites:
        gw = s.netns
        cmds += [
            ["-n", gw, "link", "add", BRIDGE, "type", "bridge"],
            ["-n", gw, "addr", "add", f"{s.gateway}/24", "dev", BRIDGE],
            ["-n", gw, "link", "set", BRIDGE, "up"],
        ]
        for h in s.hosts:
            port = f"h-{h.name}"
            cmds += [
                # Both ends are born in their namespaces: nothing appears in the host's.
                ["link", "add", "name", HOST_IF, "netns", h.netns, "type", "veth"]
                + ["peer", "name", port, "netns", gw],
                ["-n", gw, "link", "set", port, "master", BRIDGE],
                ["-n", gw, "link", "set", port, "up"],
                ["-n", h.netns, "addr", "add", f"{h.addr}/{h.prefixlen}", "dev", HOST_IF],
                ["-n", h.netns, "link", "set", HOST_IF, "up"],
                ["-n", h.netns, "route", "add", "default", "via", h.gateway],
            ]
    a, b = p.sites
    cmds.append(
        ["link", "add", "name", UPLINK, "netns", a.netns, "type", "veth"]
        + ["peer", "name", UPLINK, "netns", b.netns]
    )
    for s, other in ((a, b), (b, a)):
        cmds += [
            ["-n", s.netns, "addr", "add", f"{s.uplink_addr}/{LINK_NET.prefixlen}", "dev", UPLINK],
            ["-n", s.netns, "link", "set", UPLINK, "up"],
            ["-n", s.netns, "route", "add", other.subnet, "via", other.uplink_addr],
        ]
    return cmds


def forwarding_commands(p: Plan) -> list[list[str]]:
    """Turn on IPv4 forwarding in the gateways only (the sysctl is per namespace)."""
    return [
        ["ip", "netns", "exec", s.netns, "sysctl", "-q", "-w", "net.ipv4.ip_forward=1"]
        for s in p.sites
    ]


def link_commands(prefix: str, state: str) -> list[list[str]]:
    """Take the inter-site link down or up (both ends: each gateway sees its carrier go).

    A device going down takes its routes with it, so ``up`` puts the route to the other
    site back. The gateways' addresses do not depend on the hosts: any plan of the prefix has
    them.
    """
    if state not in ("up", "down"):
        raise SitesError(f"link state: expected 'up' or 'down', got {state!r}")
    a, b = plan(prefix, ["x"], ["x"]).sites
    cmds = [["-n", s.netns, "link", "set", UPLINK, state] for s in (a, b)]
    if state == "up":
        cmds += [
            ["-n", s.netns, "route", "replace", other.subnet, "via", other.uplink_addr]
            for s, other in ((a, b), (b, a))
        ]
    return cmds


def owned(prefix: str, names: list[str]) -> list[str]:
    """The namespaces among ``names`` that a layout with ``prefix`` made.

    Exactly ``<prefix>-<site>-<host>``: host names have no dash, so prefix ``drho`` never
    claims the namespaces of prefix ``drho-a`` (``drho-a-a-gw``).
    """
    pattern = re.compile(rf"^{re.escape(prefix)}-[{''.join(SITES)}]-(gw|[a-z0-9]{{1,12}})$")
    return [n for n in names if pattern.match(n)]


# -- running it ----------------------------------------------------------------------------------


def available() -> str | None:
    """None if namespaces can be made here, else why not (for a skip or an error message)."""
    if shutil.which("ip") is None:
        return "the ip command (iproute2) is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root (ip netns add); run as root"
    probe = f"drho-probe-{os.getpid()}"
    try:
        run_ip(["netns", "add", probe])
    except SitesError as exc:
        return f"ip netns is not permitted here: {exc}"
    try:
        run_ip(["netns", "del", probe])
    except SitesError:
        pass
    return None


def run_ip(args: list[str], timeout_s: float = 10.0) -> str:
    """Run ``ip ARGS``; its stdout, or SitesError with its stderr."""
    return run([shutil.which("ip") or "ip", *args], timeout_s)


def run(argv: list[str], timeout_s: float = 10.0) -> str:
    try:
        r = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise SitesError(f"{' '.join(argv)}: {exc}") from None
    if r.returncode != 0:
        raise SitesError(f"{' '.join(argv)}: {r.stderr.strip() or f'exit {r.returncode}'}")
    return r.stdout


def list_netns() -> list[str]:
    out = run_ip(["netns", "list"])
    return [line.split()[0] for line in out.splitlines() if line.strip()]


def up(p: Plan) -> Plan:
    """Build ``p``; on any failure remove what was made and raise SitesError."""
    # One layout per prefix: then ``down(prefix)`` removes exactly one layout.
    clash = owned(p.prefix, list_netns())
    if clash:
        raise SitesError(
            f"namespaces already exist: {', '.join(clash)} "
            f"(another layout with prefix {p.prefix!r}? `python -m deploy.sites down "
            f"--prefix {p.prefix}` removes them)"
        )
    try:
        for cmd in up_commands(p):
            run_ip(cmd)
        for cmd in forwarding_commands(p):
            run(cmd)
    except BaseException:
        _delete([ns for ns in p.namespaces if ns in set(list_netns())])
        raise
    return p


def down(prefix: str) -> list[str]:
    """Delete every namespace of ``prefix`` (and with them their links); the names deleted.

    Tries all of them and raises SitesError at the end if one could not be deleted. A
    namespace that still has processes in it disappears from /run/netns at once and from the
    kernel when its last process exits.
    """
    check_prefix(prefix)
    return _delete(owned(prefix, list_netns()))


def _delete(names: list[str]) -> list[str]:
    gone, failed = [], []
    for ns in names:
        try:
            run_ip(["netns", "del", ns])
            gone.append(ns)
        except SitesError as exc:
            failed.append(str(exc))
    if failed:
        raise SitesError("; ".join(failed))
    return gone


@contextlib.contextmanager
def sites(p: Plan) -> Iterator[Plan]:
    """``up(p)`` for the body of a ``with``; ``down`` afterwards, whatever happened."""
    up(p)
    try:
        yield p
    finally:
        down(p.prefix)


def exec_argv(netns: str, argv: list[str]) -> list[str]:
    """``argv`` run inside ``netns`` (``ip netns exec`` execs it, keeping its pid)."""
    return [shutil.which("ip") or "ip", "netns", "exec", netns, *argv]


def discover(prefix: str) -> dict[str, str]:
    """``<site>-<host>`` -> namespace, for a layout made earlier (read from ``ip netns list``)."""
    out = {}
    for ns in owned(prefix, list_netns()):
        label = ns[len(prefix) + 1 :]
        if not label.endswith("-gw"):
            out[label] = ns
    return out


def addresses(netns: str) -> list[str]:
    """IPv4 addresses of ``netns``'s ``eth0``."""
    try:
        data = json.loads(run_ip(["-n", netns, "-j", "-4", "addr", "show", "dev", HOST_IF]))
    except (SitesError, ValueError):
        return []
    return [a["local"] for item in data for a in item.get("addr_info", []) if "local" in a]


# -- CLI -----------------------------------------------------------------------------------------


def _hosts(text: str) -> list[str]:
    return [h.strip() for h in text.split(",") if h.strip()]


def _print_plan(p: Plan, as_json: bool) -> None:
    if as_json:
        print(json.dumps(p.to_json(), indent=2))
        return
    a, b = p.sites
    print(f"inter-site link: {a.netns} {a.uplink_addr} <-> {b.netns} {b.uplink_addr}")
    for s in p.sites:
        print(f"site {s.name}: {s.subnet}, gateway {s.gateway} ({s.netns})")
        for h in s.hosts:
            print(f"  {h.label:<16} {h.addr:<12} ip netns exec {h.netns} ...")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m deploy.sites",
        description=(
            "Build two 'sites' of network namespaces on this machine (one namespace per host, "
            "a bridge and a gateway per site, one link between the sites) to try a multi-host "
            "drho layout with `ip netns exec`. Needs root. See deploy/README.md."
        ),
    )
    sub = ap.add_subparsers(dest="cmd", required=True)

    def with_prefix(p):
        p.add_argument(
            "--prefix",
            default=DEFAULT_PREFIX,
            help=f"namespace name prefix, unique per layout (default: {DEFAULT_PREFIX})",
        )

    p_up = sub.add_parser("up", help="create the namespaces, links, addresses and routes")
    with_prefix(p_up)
    p_up.add_argument(
        "--site-a",
        default=",".join(DEFAULT_SITE_A),
        metavar="HOSTS",
        help=f"comma-separated host names of site a (default: {','.join(DEFAULT_SITE_A)})",
    )
    p_up.add_argument(
        "--site-b",
        default=",".join(DEFAULT_SITE_B),
        metavar="HOSTS",
        help=f"comma-separated host names of site b (default: {','.join(DEFAULT_SITE_B)})",
    )
    p_up.add_argument("--json", action="store_true", help="print the layout as JSON")
    p_up.add_argument(
        "--dry-run", action="store_true", help="print the ip commands instead of running them"
    )
    p_show = sub.add_parser("show", help="list the hosts of a layout and their addresses")
    with_prefix(p_show)
    p_show.add_argument("--json", action="store_true", help="print JSON")
    p_exec = sub.add_parser("exec", help="run a command inside one host's namespace")
    with_prefix(p_exec)
    p_exec.add_argument("host", help="<site>-<host> (e.g. b-router), or <host> if unique")
    p_exec.add_argument("command", nargs=argparse.REMAINDER, help="the command, after --")
    p_link = sub.add_parser("link", help="cut or restore the inter-site link")
    with_prefix(p_link)
    p_link.add_argument("state", choices=("down", "up"))
    p_down = sub.add_parser("down", help="delete every namespace of the prefix")
    with_prefix(p_down)
    args = ap.parse_args(argv)
    prog = "deploy.sites"

    try:
        if args.cmd == "up":
            try:
                p = plan(args.prefix, _hosts(args.site_a), _hosts(args.site_b))
            except SitesError as exc:  # bad input: a usage error
                print(f"{prog}: {exc}", file=sys.stderr)
                return 2
            if args.dry_run:
                for cmd in up_commands(p):
                    print("ip " + " ".join(cmd))
                for cmd in forwarding_commands(p):
                    print(" ".join(cmd))
                return 0
            why = available()
            if why:
                print(f"{prog}: {why}", file=sys.stderr)
                return 1
            up(p)
            _print_plan(p, args.json)
            return 0
        if args.cmd == "show":
            found = {label: (ns, addresses(ns)) for label, ns in discover(args.prefix).items()}
            if args.json:
                print(json.dumps({k: {"netns": ns, "addr": a} for k, (ns, a) in found.items()}))
            elif not found:
                print(f"{prog}: no layout with prefix {args.prefix!r}", file=sys.stderr)
                return 1
            for label, (ns, addrs) in sorted(found.items()):
                if not args.json:
                    print(f"{label:<16} {' '.join(addrs) or '-':<12} {ns}")
            return 0
        if args.cmd == "exec":
            command = args.command[1:] if args.command[:1] == ["--"] else args.command
            if not command:
                print(f"{prog}: exec needs a command after the host", file=sys.stderr)
                return 2
            found = discover(args.prefix)
            hits = [ns for label, ns in found.items() if args.host in (label, label[2:])]
            if len(hits) != 1:
                what = "ambiguous host" if hits else "no such host"
                print(
                    f"{prog}: {what} {args.host!r} (hosts: {', '.join(sorted(found)) or 'none'})",
                    file=sys.stderr,
                )
                return 2
            argv2 = exec_argv(hits[0], command)
            os.execvp(argv2[0], argv2)
        if args.cmd == "link":
            for cmd in link_commands(args.prefix, args.state):
                run_ip(cmd)
            return 0
        if args.cmd == "down":
            gone = down(args.prefix)
            print(
                f"{prog}: deleted {len(gone)} namespaces" + (f": {' '.join(gone)}" if gone else "")
            )
            return 0
    except SitesError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # output piped into head
        return 1
    return 2


if __name__ == "__main__":
    sys.exit(main())
