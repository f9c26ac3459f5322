"""JSON Schemas of the message types, derived from their FIELDS tables (registered in MCAP)."""

from __future__ import annotations

import json

from protocol.codec import VERSION_FIELD
from protocol.fields import object_schema
from protocol.messages import MESSAGE_TYPES, PROTOCOL_VERSION


def json_schema(type_name: str) -> dict:
    """The JSON Schema of one message type (binary arrays described as base64 strings)."""
    cls = MESSAGE_TYPES[type_name]
    schema = object_schema(cls)
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["properties"][VERSION_FIELD] = {"const": PROTOCOL_VERSION}
    schema["required"].append(VERSION_FIELD)
    return schema


def json_schema_bytes(type_name: str) -> bytes:
    return json.dumps(json_schema(type_name), sort_keys=True).encode()
