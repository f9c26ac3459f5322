"""msgpack codec: ``encode(msg) -> bytes`` and ``decode(cls, data) -> msg``.

The wire form is a msgpack map of the message's fields plus ``ver`` (the protocol version).
Decoding validates type, presence, array shape and finiteness of every field and raises one
``ProtocolError`` naming the field; it never returns a half-checked message.
"""

from __future__ import annotations

from typing import Any, TypeVar

import msgpack

from protocol.errors import ProtocolError
from protocol.fields import pack_fields, unpack_fields
from protocol.messages import MESSAGE_TYPES, PROTOCOL_VERSION

T = TypeVar("T")

VERSION_FIELD = "ver"
MAX_MESSAGE_BYTES = 16 * 1024 * 1024


def encode(msg: Any) -> bytes:
    """Pack a message dataclass to msgpack bytes."""
    body = pack_fields(msg, type(msg).FIELDS)
    body[VERSION_FIELD] = PROTOCOL_VERSION
    return msgpack.packb(body, use_bin_type=True)


def decode(cls: type[T], data: bytes | bytearray | memoryview) -> T:
    """Unpack and validate ``data`` as a ``cls`` message; raise ProtocolError on any defect."""
    if len(data) > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"message of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}", "message")
    try:
        raw = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise ProtocolError(f"not a msgpack message: {exc}", "message") from None
    if not isinstance(raw, dict):
        raise ProtocolError(f"expected a msgpack map, got {type(raw).__name__}", "message")
    ver = raw.get(VERSION_FIELD)
    if ver != PROTOCOL_VERSION:
        raise ProtocolError(
            f"{VERSION_FIELD}: expected protocol version {PROTOCOL_VERSION}, got {ver!r}",
            VERSION_FIELD,
        )
    return cls(**unpack_fields(raw, cls.FIELDS))


def decode_named(type_name: str, data: bytes | bytearray | memoryview) -> Any:
    """Decode by message type name (as returned by ``Keys.message_type_for``)."""
    try:
        cls = MESSAGE_TYPES[type_name]
    except KeyError:
        raise ProtocolError(f"unknown message type {type_name!r}", "type") from None
    return decode(cls, data)
