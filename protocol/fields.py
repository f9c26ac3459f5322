"""Field kinds of the wire messages: each knows how to pack, validate-unpack and describe itself.

A message type is a dataclass whose ``FIELDS`` maps field name -> one of these kinds; the codec
(``protocol.codec``) and the JSON Schemas (``protocol.schemas``) are derived from that one table,
so the three can never disagree.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from protocol.errors import ProtocolError


class Kind:
    """One field's wire form."""

    optional = False

    def pack(self, value: Any) -> Any:  # pragma: no cover - interface
        raise NotImplementedError

    def unpack(self, raw: Any, field: str) -> Any:  # pragma: no cover - interface
        raise NotImplementedError

    def schema(self) -> dict:  # pragma: no cover - interface
        raise NotImplementedError


@dataclass(frozen=True)
class Float(Kind):
    """A float64 scalar; ``finite`` rejects NaN/inf, ``min``/``max`` bound it."""

    finite: bool = True
    min: float | None = None
    max: float | None = None
    doc: str = ""

    def pack(self, value: Any) -> float:
        return float(value)

    def unpack(self, raw: Any, field: str) -> float:
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            raise ProtocolError(f"{field}: expected a number, got {type(raw).__name__}", field)
        x = float(raw)
        if self.finite and not math.isfinite(x):
            raise ProtocolError(f"{field}: expected a finite number, got {x}", field)
        if math.isnan(x):
            raise ProtocolError(f"{field}: NaN is not allowed", field)
        if self.min is not None and x < self.min:
            raise ProtocolError(f"{field}: expected >= {self.min}, got {x}", field)
        if self.max is not None and x > self.max:
            raise ProtocolError(f"{field}: expected <= {self.max}, got {x}", field)
        return x

    def schema(self) -> dict:
        s: dict = {"type": "number", "description": self.doc}
        if self.min is not None:
            s["minimum"] = self.min
        if self.max is not None:
            s["maximum"] = self.max
        return s


@dataclass(frozen=True)
class Int(Kind):
    min: int | None = None
    max: int | None = None
    doc: str = ""

    def pack(self, value: Any) -> int:
        return int(value)

    def unpack(self, raw: Any, field: str) -> int:
        if isinstance(raw, bool) or not isinstance(raw, int):
            raise ProtocolError(f"{field}: expected an integer, got {type(raw).__name__}", field)
        if self.min is not None and raw < self.min:
            raise ProtocolError(f"{field}: expected >= {self.min}, got {raw}", field)
        if self.max is not None and raw > self.max:
            raise ProtocolError(f"{field}: expected <= {self.max}, got {raw}", field)
        return raw

    def schema(self) -> dict:
        s: dict = {"type": "integer", "description": self.doc}
        if self.min is not None:
            s["minimum"] = self.min
        if self.max is not None:
            s["maximum"] = self.max
        return s


@dataclass(frozen=True)
class Bool(Kind):
    doc: str = ""

    def pack(self, value: Any) -> bool:
        return bool(value)

    def unpack(self, raw: Any, field: str) -> bool:
        if not isinstance(raw, bool):
            raise ProtocolError(f"{field}: expected a boolean, got {type(raw).__name__}", field)
        return raw

    def schema(self) -> dict:
        return {"type": "boolean", "description": self.doc}


@dataclass(frozen=True)
class Str(Kind):
    choices: tuple[str, ...] | None = None
    max_len: int = 256
    doc: str = ""

    def pack(self, value: Any) -> str:
        return str(value)

    def unpack(self, raw: Any, field: str) -> str:
        if not isinstance(raw, str):
            raise ProtocolError(f"{field}: expected a string, got {type(raw).__name__}", field)
        if len(raw) > self.max_len:
            raise ProtocolError(f"{field}: longer than {self.max_len} characters", field)
        if self.choices is not None and raw not in self.choices:
            raise ProtocolError(
                f"{field}: expected one of {list(self.choices)}, got {raw!r}", field
            )
        return raw

    def schema(self) -> dict:
        s: dict = {"type": "string", "description": self.doc}
        if self.choices is not None:
            s["enum"] = list(self.choices)
        return s


_SMALL = 16  # float arrays up to this many values are checked without numpy
_STRUCT_CHAR = {2: "e", 4: "f", 8: "d"}


@dataclass(frozen=True)
class Array(Kind):
    """A numeric array packed as little-endian bytes.

    ``shape`` is a tuple where ``None`` is a free dimension, e.g. ``(2,)`` for a 2-vector or
    ``(None, 2)`` for m x 2 points; ``min_rows``/``max_rows`` bound the first free dimension.
    ``allow_inf`` lets +/-inf through (LiDAR "no return"); NaN is always rejected for floats.
    ``bounds``: every finite value within ``[lo, hi]``: a well-formed but absurd value (a
    position of 1e300 m) is as unusable to a receiver as a malformed one.
    """

    dtype: str = "<f8"
    shape: tuple[int | None, ...] = (None,)
    min_rows: int = 0
    max_rows: int = 1_000_000
    allow_inf: bool = False
    bounds: tuple[float, float] | None = None
    doc: str = ""

    def pack(self, value: Any) -> bytes:
        arr = np.ascontiguousarray(np.asarray(value, dtype=self.dtype))
        return arr.tobytes()

    @cached_property
    def _layout(self) -> tuple:
        """(wire dtype, native dtype, item bytes, values per row or in all, has a free dimension,
        struct format prefix for floats or None): computed once per field kind, not per message
        (per-call overhead dominated decoding)."""
        dt = np.dtype(self.dtype)
        fixed = math.prod(d for d in self.shape if d is not None)
        fmt = (dt.str[0], _STRUCT_CHAR[dt.itemsize]) if dt.kind == "f" else None
        return dt, dt.newbyteorder("="), dt.itemsize, fixed, None in self.shape, fmt

    def unpack(self, raw: Any, field: str) -> np.ndarray:
        if not isinstance(raw, (bytes, bytearray, memoryview)):
            raise ProtocolError(
                f"{field}: expected packed {self.dtype} bytes, got {type(raw).__name__}", field
            )
        dt, native, itemsize, fixed, free, fmt = self._layout
        raw = bytes(raw)
        n_bytes = len(raw)
        if n_bytes % itemsize:
            raise ProtocolError(
                f"{field}: {n_bytes} bytes is not a whole number of {self.dtype} items", field
            )
        size = n_bytes // itemsize
        if free:
            if size % fixed:
                raise ProtocolError(
                    f"{field}: {size} values do not fill rows of shape {self.shape}", field
                )
            rows = size // fixed
            if not self.min_rows <= rows <= self.max_rows:
                raise ProtocolError(
                    f"{field}: expected {self.min_rows}..{self.max_rows} rows, got {rows}", field
                )
            shape = tuple(rows if d is None else d for d in self.shape)
        else:
            if size != fixed:
                raise ProtocolError(
                    f"{field}: expected {fixed} values (shape {self.shape}), got {size}", field
                )
            shape = self.shape
        if fmt is None:
            return np.frombuffer(raw, dtype=dt).astype(native).reshape(shape)
        if size <= _SMALL:
            # States, odometry, waypoints: a handful of floats, checked as Python floats (a
            # fifth of the time of numpy's per-call overhead on 2-vectors).
            vals = struct.unpack(f"{fmt[0]}{size}{fmt[1]}", raw)
            if not all(map(math.isfinite, vals)):
                self._reject_nonfinite(any(map(math.isnan, vals)), field)
            if self.bounds is not None:
                lo, hi = self.bounds
                if not all(lo <= x <= hi for x in vals if math.isfinite(x)):
                    self._reject_bounds(field)
            return np.array(vals, dtype=native).reshape(shape)
        arr = np.frombuffer(raw, dtype=dt).astype(native).reshape(shape)
        # One finiteness pass in the common case; NaN vs inf is told apart only on a defect.
        if not np.isfinite(arr).all():
            self._reject_nonfinite(bool(np.isnan(arr).any()), field)
        if self.bounds is not None and arr.size:
            finite = arr[np.isfinite(arr)] if self.allow_inf else arr
            if finite.size and (finite.min() < self.bounds[0] or finite.max() > self.bounds[1]):
                self._reject_bounds(field)
        return arr

    def _reject_bounds(self, field: str) -> None:
        lo, hi = self.bounds
        raise ProtocolError(f"{field}: expected values within [{lo:g}, {hi:g}]", field)

    def _reject_nonfinite(self, has_nan: bool, field: str) -> None:
        if has_nan:
            raise ProtocolError(f"{field}: NaN is not allowed", field)
        if not self.allow_inf:
            raise ProtocolError(f"{field}: expected finite values", field)

    def schema(self) -> dict:
        return {
            "type": "string",
            "contentEncoding": "base64",
            "description": (
                f"{self.doc} (packed little-endian {np.dtype(self.dtype).name}, shape "
                f"{tuple('n' if d is None else d for d in self.shape)})"
            ).strip(),
        }


@dataclass(frozen=True)
class Optional(Kind):
    """``inner`` or absent/nil."""

    inner: Kind = Float()
    optional = True

    def pack(self, value: Any) -> Any:
        return None if value is None else self.inner.pack(value)

    def unpack(self, raw: Any, field: str) -> Any:
        return None if raw is None else self.inner.unpack(raw, field)

    def schema(self) -> dict:
        return {"anyOf": [self.inner.schema(), {"type": "null"}]}


@dataclass(frozen=True)
class ListOf(Kind):
    """A list of ``inner`` values (``inner`` may be a ``Record``)."""

    inner: Kind = Float()
    min_len: int = 0
    max_len: int = 100_000
    doc: str = ""

    def pack(self, value: Any) -> list:
        return [self.inner.pack(v) for v in value]

    def unpack(self, raw: Any, field: str) -> tuple:
        if not isinstance(raw, (list, tuple)):
            raise ProtocolError(f"{field}: expected a list, got {type(raw).__name__}", field)
        if not self.min_len <= len(raw) <= self.max_len:
            raise ProtocolError(
                f"{field}: expected {self.min_len}..{self.max_len} items, got {len(raw)}", field
            )
        return tuple(self.inner.unpack(v, f"{field}[{i}]") for i, v in enumerate(raw))

    def schema(self) -> dict:
        return {
            "type": "array",
            "items": self.inner.schema(),
            "minItems": self.min_len,
            "description": self.doc,
        }


@dataclass(frozen=True)
class Record(Kind):
    """A nested dataclass ``cls`` with its own ``FIELDS`` table."""

    cls: type = object

    def pack(self, value: Any) -> dict:
        return pack_fields(value, self.cls.FIELDS)

    def unpack(self, raw: Any, field: str) -> Any:
        return self.cls(**unpack_fields(raw, self.cls.FIELDS, field))

    def schema(self) -> dict:
        return object_schema(self.cls)


def pack_fields(obj: Any, fields: dict[str, Kind]) -> dict:
    out = {}
    for name, kind in fields.items():
        value = getattr(obj, name)
        if value is None and kind.optional:
            continue
        out[name] = kind.pack(value)
    return out


def unpack_fields(raw: Any, fields: dict[str, Kind], prefix: str = "") -> dict:
    if not isinstance(raw, dict):
        raise ProtocolError(
            f"{prefix or 'message'}: expected a map, got {type(raw).__name__}", prefix or None
        )
    out = {}
    for name, kind in fields.items():
        path = f"{prefix}.{name}" if prefix else name
        if name not in raw:
            if kind.optional:
                out[name] = None
                continue
            raise ProtocolError(f"{path}: missing field", path)
        out[name] = kind.unpack(raw[name], path)
    return out


def object_schema(cls: type) -> dict:
    props = {name: kind.schema() for name, kind in cls.FIELDS.items()}
    required = [name for name, kind in cls.FIELDS.items() if not kind.optional]
    return {
        "type": "object",
        "title": cls.__name__,
        "description": (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else "",
        "properties": props,
        "required": required,
    }
