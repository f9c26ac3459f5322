"""The protocol package's one exception."""

from __future__ import annotations


class ProtocolError(ValueError):
    """A message or key that does not follow the wire contract.

    ``field`` names the offending field (dotted for nested ones), so a receiver can count and
    log *why* it dropped a message.
    """

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field
