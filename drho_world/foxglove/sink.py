"""Logging ``scene.Out`` records to a Foxglove SDK context: one channel per topic, made on first
use with the message's Foxglove schema (protobuf) or, for a dict, its JSON Schema.

A context's sinks (a WebSocket server, an MCAP writer) get every message logged on it. Logging
is the SDK's: it never blocks on a client (each WebSocket client has its own bounded backlog,
which drops its oldest message when full).
"""

from __future__ import annotations

import foxglove
from foxglove import channels as fox_channels


class Sink:
    """Channels of one ``foxglove.Context`` by topic."""

    def __init__(self, context: foxglove.Context) -> None:
        self.context = context
        self._channels: dict[str, object] = {}
        self.logged = 0

    def channel(self, out):
        ch = self._channels.get(out.topic)
        if ch is None:
            if isinstance(out.msg, dict):
                ch = foxglove.Channel(out.topic, schema=out.schema or {}, context=self.context)
            else:
                cls = getattr(fox_channels, f"{type(out.msg).__name__}Channel")
                ch = cls(out.topic, context=self.context)
            self._channels[out.topic] = ch
        return ch

    def wants(self, topic: str) -> bool:
        """Whether a message on ``topic`` would reach anyone: a topic with no channel yet must
        be logged once, so that it is advertised."""
        ch = self._channels.get(topic)
        return ch is None or ch.has_sinks()

    def subscribed(self, topic: str) -> bool:
        """Whether a sink (a client) takes ``topic``'s channel; False for no channel yet."""
        ch = self._channels.get(topic)
        return ch is not None and ch.has_sinks()

    def log(self, outs) -> None:
        for out in outs:
            self.channel(out).log(out.msg, log_time=out.log_time_ns)
            self.logged += 1

    @property
    def topics(self) -> list[str]:
        return sorted(self._channels)

    def close(self) -> None:
        for ch in self._channels.values():
            ch.close()
        self._channels.clear()
