"""Helpers for the two-site tests (test_sites.py): processes inside network namespaces, and a
small Zenoh "actor" process that a test drives line by line.

The actor (``python -m tests.integration.netns_helpers actor ...``, started through
``ip netns exec``) opens one real Zenoh session inside its namespace and answers JSON commands
on stdin, one per line: declare a subscriber, a publisher or a liveliness token, put, report
what it heard. Sessions opened in the test process would live in the host's namespace; an actor
is a real process on its "host".
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

from tests.helpers import REPO, Procs

ACTOR_MODULE = "tests.integration.netns_helpers"


class NetnsProcs(Procs):
    """``Procs`` whose processes can start inside a namespace (``ip netns exec`` execs the
    command, so the pid, the process group and the kill at teardown stay those of Procs)."""

    def start_in(
        self,
        netns: str,
        *args: str,
        module: str = "drho_world",
        name: str | None = None,
        env: dict | None = None,
        stdin=subprocess.DEVNULL,
    ) -> subprocess.Popen:
        from deploy.sites import exec_argv

        tag = name or f"p{len(self.items)}"
        out, err = self.tmp / f"{tag}.out", self.tmp / f"{tag}.err"
        e = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(REPO), **(env or {}))
        proc = subprocess.Popen(
            exec_argv(netns, [sys.executable, "-m", module, *args]),
            stdout=out.open("w") if stdin is subprocess.DEVNULL else subprocess.PIPE,
            stderr=err.open("w"),
            stdin=stdin,
            cwd=self.tmp,
            env=e,
            start_new_session=True,
            text=stdin is not subprocess.DEVNULL,
        )
        self.items.append((proc, out, err))
        return proc

    def output(self, proc: subprocess.Popen) -> tuple[str, str]:
        for p, out, err in self.items:
            if p is proc:
                return (out.read_text() if out.exists() else ""), err.read_text()
        raise KeyError(proc)


class ActorError(RuntimeError):
    pass


class Actor:
    """The test's handle on an actor process: ``call(op, **args)`` returns its answer."""

    def __init__(self, procs: NetnsProcs, netns: str, name: str, *args: str) -> None:
        self.name = name
        self.procs = procs
        self.proc = procs.start_in(
            netns, "actor", *args, module=ACTOR_MODULE, name=name, stdin=subprocess.PIPE
        )
        self._lines: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        self.hello = self._answer(timeout=30)

    def _read(self) -> None:
        for line in self.proc.stdout:
            self._lines.put(line)
        self._lines.put(None)

    def _answer(self, timeout: float) -> dict:
        try:
            line = self._lines.get(timeout=timeout)
        except queue.Empty:
            raise ActorError(f"actor {self.name}: no answer within {timeout} s") from None
        if line is None:
            self.proc.wait(5)
            err = self.procs.output(self.proc)[1]
            raise ActorError(f"actor {self.name} exited {self.proc.returncode}: {err[-1500:]}")
        msg = json.loads(line)
        if not msg.get("ok"):
            raise ActorError(f"actor {self.name}: {msg.get('error')}")
        return msg

    def call(self, op: str, timeout: float = 20.0, **args) -> dict:
        self.proc.stdin.write(json.dumps({"op": op, **args}) + "\n")
        self.proc.stdin.flush()
        return self._answer(timeout)

    def heard(self, sub: str) -> list[tuple[str, bytes, int]]:
        """``(key, payload, wall receive ns)`` of every sample subscriber ``sub`` got."""
        items = self.call("heard", id=sub)["items"]
        return [(k, base64.b64decode(p), t) for k, p, t in items]

    def count(self, sub: str) -> tuple[int, bytes | None]:
        """How many samples ``sub`` got, and the last payload."""
        a = self.call("count", id=sub)
        return a["n"], None if a["last"] is None else base64.b64decode(a["last"])

    def put(self, pub: str, data: bytes) -> None:
        self.call("put", id=pub, data=base64.b64encode(data).decode())

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.call("close", timeout=10)
            except (ActorError, OSError, ValueError):
                pass
        self.procs.stop(self.proc)


def actor_args(
    config: Path | str,
    connect: list[str] | str,
    *,
    listen: list[str] | None = None,
    mode: str | None = None,
    **extra,
) -> list[str]:
    """Command-line arguments of an actor: a deploy config, endpoints, extra config keys
    (``/`` written as ``__``, values JSON-encoded)."""
    args = ["--config", str(config)]
    for ep in [connect] if isinstance(connect, str) else connect:
        args += ["--connect", ep]
    for ep in listen or []:
        args += ["--listen", ep]
    if mode:
        args += ["--mode", mode]
    for key, value in extra.items():
        args += ["--set", f"{key.replace('__', '/')}={json.dumps(value)}"]
    return args


def wait_lines(path: Path, text: str, count: int = 1, timeout: float = 20.0) -> bool:
    """True once ``text`` occurs ``count`` times in the file ``path``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and path.read_text().count(text) >= count:
            return True
        time.sleep(0.05)
    return False


# -- the actor process ---------------------------------------------------------------------------


def _actor(args: argparse.Namespace) -> int:
    import zenoh

    def say(**msg) -> None:
        print(json.dumps(msg), flush=True)

    try:
        cfg = zenoh.Config.from_file(args.config)
        if args.mode:
            cfg.insert_json5("mode", json.dumps(args.mode))
        cfg.insert_json5("connect/endpoints", json.dumps(args.connect))
        if args.listen:
            cfg.insert_json5("listen/endpoints", json.dumps(args.listen))
        for item in args.set:
            key, _, value = item.partition("=")
            cfg.insert_json5(key, value)
        session = zenoh.open(cfg)
    except Exception as exc:  # refused (TLS, login) or unreachable: the test wants the reason
        say(ok=False, error=f"{type(exc).__name__}: {exc}")
        return 1
    say(ok=True, zid=str(session.info.zid()))
    subs, pubs, heard, tokens = {}, {}, {}, []
    lock = threading.Lock()

    def keep(sid):
        def on_sample(sample) -> None:
            item = (str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())
            with lock:
                heard[sid].append(item)

        return on_sample

    for line in sys.stdin:
        try:
            cmd = json.loads(line)
            op = cmd["op"]
            if op == "sub":
                heard[cmd["id"]] = []
                origin = zenoh.Locality.REMOTE if cmd.get("remote") else zenoh.Locality.ANY
                subs[cmd["id"]] = session.declare_subscriber(
                    cmd["key"], keep(cmd["id"]), allowed_origin=origin
                )
                say(ok=True)
            elif op == "pub":
                pubs[cmd["id"]] = session.declare_publisher(cmd["key"])
                say(ok=True)
            elif op == "put":
                pubs[cmd["id"]].put(base64.b64decode(cmd["data"]))
                say(ok=True)
            elif op == "matching":
                say(ok=True, matching=bool(pubs[cmd["id"]].matching_status.matching))
            elif op == "token":
                tokens.append(session.liveliness().declare_token(cmd["key"]))
                say(ok=True)
            elif op == "heard":
                with lock:
                    items = [(k, base64.b64encode(p).decode(), t) for k, p, t in heard[cmd["id"]]]
                say(ok=True, items=items)
            elif op == "count":  # how many, and the last payload: cheap on busy keys
                with lock:
                    items = heard[cmd["id"]]
                    last = base64.b64encode(items[-1][1]).decode() if items else None
                    say(ok=True, n=len(items), last=last)
            elif op == "stamps":
                # States stamped with wall time since ``epoch_ns`` (sim-time bounds allow no
                # UNIX time): a recorder's publish_time then gives each one's send time.
                import numpy as np

                from protocol import State, encode

                pub = pubs[cmd["id"]]
                z = np.zeros(2)
                period = 1.0 / cmd["rate_hz"]
                for _ in range(cmd["n"]):
                    stamp = (time.time_ns() - cmd["epoch_ns"]) / 1e9
                    pub.put(encode(State(stamp=stamp, p=z, v=z, a=z, size=np.array([0.2]))))
                    time.sleep(period)
                say(ok=True)
            elif op == "info":
                say(
                    ok=True,
                    routers=[str(z) for z in session.info.routers_zid()],
                    peers=[str(z) for z in session.info.peers_zid()],
                    links=[str(lk.dst) for lk in session.info.links()],
                )
            elif op == "close":
                say(ok=True)
                break
            else:
                say(ok=False, error=f"unknown op {op!r}")
        except Exception as exc:
            say(ok=False, error=f"{type(exc).__name__}: {exc}")
    session.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tests.integration.netns_helpers")
    sub = ap.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("actor", help="one Zenoh session driven by JSON lines on stdin")
    a.add_argument("--config", required=True, help="Zenoh JSON5 config file")
    a.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    a.add_argument("--listen", action="append", default=[], metavar="ENDPOINT")
    a.add_argument("--mode", choices=("peer", "client", "router"))
    a.add_argument("--set", action="append", default=[], metavar="KEY=JSON")
    args = ap.parse_args(argv)
    return _actor(args)


if __name__ == "__main__":
    sys.exit(main())
