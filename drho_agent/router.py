"""A Zenoh router in a Python process: the fixed point of a site that robots connect to.

No standalone Zenoh router binary is installable here, and a Python session in ``mode: "router"``
routes for clients and peers like one, so ``drho-agent router`` is this module plus signal
handling. Configuration follows ``protocol.transport``: a ``deploy/*.json5`` file, with
``--listen``/``--connect`` replacing its endpoint lists; the mode is always forced to router.
"""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass

from protocol.transport import DEFAULT_HUB, TransportError, TransportOptions, make_config


@dataclass
class RouterStats:
    """How many sessions of other processes (clients, peers, routers) connected and left."""

    opened: int = 0
    closed: int = 0


def router_options(
    listen: list[str] | None, connect: list[str] | None, config_file: str | None
) -> TransportOptions:
    """Transport options of a router.

    Without a config file and without ``listen``, listen on ``DEFAULT_HUB`` (loopback), where
    local processes look for the hub by default; a site router gets its endpoints from
    ``deploy/router.json5`` or ``--listen``.
    """
    if listen is None and config_file is None:
        listen = [DEFAULT_HUB]
    return TransportOptions(
        mode="router",
        listen=list(listen or []),
        connect=list(connect or []),
        config_file=config_file,
    )


def router_config(opts: TransportOptions, adminspace: bool = True):
    """The ``zenoh.Config`` of a router; raises TransportError on a bad file or endpoint.

    ``adminspace``: serve the read-only admin space (``@/<zid>/router``: locators, sessions,
    link-state graph), which is what operators query to see how a site is wired and how this
    process learns the ports it really listens on. Under an ACL with default deny, robots
    cannot query it.
    """
    if opts.mode != "router":
        raise TransportError(f"a router session needs mode 'router', got {opts.mode!r}")
    cfg = make_config(opts)
    if adminspace:
        try:
            cfg.insert_json5(
                "adminspace",
                json.dumps({"enabled": True, "permissions": {"read": True, "write": False}}),
            )
        except Exception as exc:
            raise TransportError(f"cannot enable the admin space: {exc}") from None
    return cfg


class Router:
    """One router session: open, report, close. Logs transports opening/closing to ``log``.

    The config is built here, so a bad file or endpoint raises TransportError before anything
    is opened; ``open()`` raises TransportError when the network refuses (port taken, ...).
    """

    def __init__(self, opts: TransportOptions, adminspace: bool = True, log=None) -> None:
        self.opts = opts
        self.adminspace = adminspace
        self.stats = RouterStats()
        self._log = log
        self._lock = threading.Lock()
        self._session = None
        self._listener = None
        self._cfg = router_config(opts, adminspace)

    @property
    def session(self):
        if self._session is None:
            raise TransportError("router is not open")
        return self._session

    def open(self) -> None:
        import zenoh

        try:
            self._session = zenoh.open(self._cfg)
        except Exception as exc:
            raise TransportError(f"cannot open the router session: {exc}") from None
        try:
            self._listener = self._session.info.declare_transport_events_listener(
                self._on_transport, history=False
            )
        except Exception as exc:  # an optional report: routing works without it
            self._say(f"no transport events ({exc}); connections will not be logged")

    def zid(self) -> str:
        return str(self.session.info.zid())

    def locators(self) -> list[str]:
        """Endpoints this router really listens on (ports resolved), or the configured ones.

        Port 0 and ``[::]`` are only resolved through the admin space; without it the
        configured endpoints are returned as they are.
        """
        if self.adminspace:
            try:
                for reply in self.session.get(f"@/{self.zid()}/router", timeout=2.0):
                    if reply.ok is not None:
                        locs = json.loads(reply.ok.payload.to_bytes()).get("locators")
                        if isinstance(locs, list) and locs:
                            return [str(x) for x in locs]
            except Exception:
                pass
        try:
            cfg = json.loads(self._cfg.get_json("listen/endpoints"))
        except Exception:
            return list(self.opts.listen)
        if isinstance(cfg, dict):  # mode-dependent value
            cfg = cfg.get("router", [])
        return [str(x) for x in cfg] if isinstance(cfg, list) else list(self.opts.listen)

    def connected(self) -> list[tuple[str, str]]:
        """``(zid, kind)`` of every session connected to this router right now."""
        return [(str(t.zid), str(t.whatami).lower()) for t in self.session.info.transports()]

    def close(self) -> None:
        if self._listener is not None:
            try:
                self._listener.undeclare()
            except Exception:
                pass
            self._listener = None
        if self._session is not None:
            self._session.close()
            self._session = None

    # Runs on a Zenoh thread: count and log, never raise.
    def _on_transport(self, event) -> None:
        try:
            import zenoh

            t = event.transport
            zid, kind = str(t.zid), str(t.whatami).lower()
            opened = event.kind == zenoh.SampleKind.PUT
            with self._lock:
                if opened:
                    self.stats.opened += 1
                else:
                    self.stats.closed += 1
            where = ""
            if opened:
                addrs = [lk.dst for lk in self._session.info.links() if str(lk.zid) == zid]
                where = f" from {', '.join(addrs)}" if addrs else ""
            self._say(f"{kind} {zid} {'connected' + where if opened else 'disconnected'}")
        except Exception as exc:
            self._say(f"transport event not understood: {exc!r}")

    def _say(self, text: str) -> None:
        if self._log is not None:
            print(f"drho-agent router: {text}", file=self._log, flush=True)
