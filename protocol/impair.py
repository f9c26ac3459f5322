"""Fault injection ("impairment") that a receiver applies to the messages it receives.

A spec ``KEY:delay=S,jitter=S,loss=P,dup=P,reorder=P`` (the ``--impair`` flag, repeatable)
impairs the messages whose key, relative to the run's ``drho/<ns>/``, matches ``KEY``. Every
option is optional; a bare ``KEY`` matches and counts but passes messages through unchanged,
which, placed first, exempts keys from a broader spec after it. ``KEY`` is a key expression as
in Zenoh: ``*`` is exactly one chunk, ``**`` any number of chunks (zero included), other chunks
are literal. When several specs match a key, **the first one wins**, in the order given.

The model, per message received on a key that a spec matches (all draws are uniform on [0, 1)):

- **loss**: with probability ``loss`` the message is dropped: no copy is delivered.
- **dup**: otherwise, with probability ``dup`` it is delivered twice; each copy draws its own
  delay and reorder below, independently.
- **delay, jitter**: each copy is held ``delay + jitter * u`` seconds, uniform on
  ``[delay, delay + jitter]``. Copies that are not reordered keep their key's order, as on an
  ordered transport (Zenoh over TCP): a copy is never released before the previous in-order copy
  of the same key, so jitter bunches messages but does not reorder them. The effective delay
  of an in-order copy stays within ``[delay, delay + jitter]``.
- **reorder**: with probability ``reorder`` a copy is held back by an extra ``W * u`` seconds,
  ``W = max(delay + jitter, REORDER_WINDOW_MIN_S)``, and is exempt from (and does not advance)
  the key's order: messages arriving within that extra hold overtake it. Whether one actually
  does depends on the traffic rate; the ``reordered`` counter counts the copies held back.

Why at the receiver: on a radio link each receiver loses and delays packets on its own, so one
published message may reach one robot and not another. Applying the impairment where messages
are received gives each receiver its own draws (seed each with ``receiver_seed``), needs neither
root nor kernel traffic shaping (``tc netem``), and leaves the publisher and the recorder, which
sees the undisturbed traffic, untouched.

Reproducibility: each concrete key that a spec matches has its own random stream, seeded from the
``Impairment`` seed, the spec's key and the concrete key, so traffic on one key never shifts the
decisions on another, and the same seed and calls give the same schedules. Every message draws
the same number of random numbers whatever the options, so changing ``loss`` from 0.2 to 0.3
reuses the same numbers (common random numbers for A/B comparisons).

The decision part (``ImpairSpec``, parsing, ``matches``, ``Impairment``) is pure; ``DelayLine``
is the one piece with a thread, releasing held copies at their time. Wiring, e.g.::

    imp = Impairment(parse_specs(args.impair), seed=receiver_seed(run_seed, robot_name))
    line = DelayLine(handle)  # handle(payload) now runs on the line's thread: keep it thread-safe
    def on_sample(sample):
        rel = keys.relative(str(sample.key_expr))
        for release_s in imp.schedule(rel, line.clock()):
            line.put(release_s, (rel, sample.payload.to_bytes()))
"""

from __future__ import annotations

import hashlib
import heapq
import math
import random
import re
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

from protocol.errors import ProtocolError

REORDER_WINDOW_MIN_S = 0.1
"""Smallest window W (s) of a reordered copy's extra hold, so that ``reorder`` alone reorders."""

MAX_KEYS = 10_000
"""Concrete keys an ``Impairment`` remembers; beyond, new keys share their spec's stream."""

DEFAULT_MAX_PENDING = 10_000
"""Items a ``DelayLine`` holds at most; a new item beyond that is dropped and counted."""

MAX_WAIT_S = 0.1
"""Longest the ``DelayLine`` worker sleeps before re-reading its clock (s)."""

# Text option name -> (ImpairSpec attribute, kind).
_OPTIONS = {
    "delay": ("delay_s", "time"),
    "jitter": ("jitter_s", "time"),
    "loss": ("loss", "prob"),
    "dup": ("dup", "prob"),
    "reorder": ("reorder", "prob"),
}
_EXPECTED = {"time": "a finite number of seconds >= 0", "prob": "a probability in [0, 1]"}
_LITERAL_CHUNK = re.compile(r"^[A-Za-z0-9_\-.]+$")


class ImpairError(ProtocolError):
    """An impairment spec that cannot be used.

    ``str`` is ``<where>: <field>: expected ...; got ...``, where ``where`` shows the spec text
    (or its place in a config list) and ``field`` is ``key``, an option name or ``option``.
    """

    def __init__(
        self, where: str, field: str, expected: str, got: object = None, detail: str | None = None
    ) -> None:
        self.where, self.expected, self.got = where, expected, got
        msg = f"{where}: {field}: expected {expected}"
        if detail is not None:
            msg += f"; {detail}"
        elif got is not None:
            msg += f"; got {got!r}"
        super().__init__(msg, field=field)


def _check_key(where: str, key: object) -> str:
    expected = "a key expression relative to drho/<ns>/ such as fleet/state or robot/*/odom"
    if not isinstance(key, str) or not key:
        raise ImpairError(where, "key", expected, key)
    chunks = key.split("/")
    if chunks[0] == "drho":
        raise ImpairError(where, "key", expected, key, detail=f"got {key!r}: drop the drho/<ns>/")
    for chunk in chunks:
        if chunk not in ("*", "**") and not _LITERAL_CHUNK.match(chunk):
            raise ImpairError(
                where,
                "key",
                expected,
                detail=f"chunk {chunk!r} of {key!r} is not *, ** or [A-Za-z0-9_-.]+",
            )
    return key


def _check_value(where: str, name: str, value: object, shown: object = None) -> float:
    kind = _OPTIONS[name][1]
    shown = value if shown is None else shown
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ImpairError(where, name, _EXPECTED[kind], shown)
    v = float(value)
    if not math.isfinite(v) or v < 0.0 or (kind == "prob" and v > 1.0):
        raise ImpairError(where, name, _EXPECTED[kind], shown)
    return v


@dataclass(frozen=True)
class ImpairSpec:
    """One impairment: which keys, and what happens to their messages (see the module doc).

    ``key``: key expression relative to ``drho/<ns>/``; ``delay_s``, ``jitter_s``: seconds >= 0;
    ``loss``, ``dup``, ``reorder``: probabilities in [0, 1]. Values are checked on construction.
    """

    key: str
    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0
    dup: float = 0.0
    reorder: float = 0.0

    def __post_init__(self) -> None:
        where = f"impair spec for {self.key!r}"
        _check_key(where, self.key)
        for name, (attr, _) in _OPTIONS.items():
            object.__setattr__(self, attr, _check_value(where, name, getattr(self, attr)))


def parse_spec(text: str) -> ImpairSpec:
    """Parse ``KEY[:OPTION=VALUE[,OPTION=VALUE...]]`` (options: delay, jitter in s; loss, dup,
    reorder in [0, 1]; each at most once). Raises ``ImpairError`` naming the spec and the field."""
    if not isinstance(text, str):
        raise ImpairError("impair spec", "spec", "a string KEY:option=value,...", text)
    where = f"impair spec {text!r}"
    key, colon, rest = text.partition(":")
    key = _check_key(where, key.strip())
    values: dict[str, float] = {}
    if colon and rest.strip():
        for item in rest.split(","):
            name, eq, raw = (s.strip() for s in item.partition("="))
            if not name and not eq:
                raise ImpairError(where, "option", "option=value", detail="got an empty option")
            if name not in _OPTIONS:
                raise ImpairError(where, name or "option", f"one of {', '.join(_OPTIONS)}", name)
            if name in values:
                raise ImpairError(where, name, "each option at most once", detail="given twice")
            kind = _OPTIONS[name][1]
            try:
                number = float(raw)
            except ValueError:
                raise ImpairError(where, name, _EXPECTED[kind], raw) from None
            values[name] = _check_value(where, name, number, shown=raw)
    return ImpairSpec(key, **{_OPTIONS[n][0]: v for n, v in values.items()})


def parse_specs(texts: Iterable[str]) -> list[ImpairSpec]:
    """``parse_spec`` of each text, in order (the order decides which spec matches first)."""
    return [parse_spec(t) for t in texts]


def parse_config(data: Mapping | list) -> list[ImpairSpec]:
    """Specs from a config file's data, in order.

    ``data`` is either a TOML-style table whose ``impair`` entry is the list (other entries are
    ignored; no ``impair`` entry means no specs), or the list itself. Each item is a spec string
    (as for ``--impair``) or a table ``{"key": "fleet/state", "delay": 0.3, "loss": 0.2}`` with
    the option names of the text form. Errors name the item, e.g. ``impair[1]: loss: ...``.
    """
    items = data.get("impair", []) if isinstance(data, Mapping) else data
    if not isinstance(items, list):
        raise ImpairError("impair", "impair", "a list of spec strings or tables", items)
    out = []
    for i, item in enumerate(items):
        where = f"impair[{i}]"
        if isinstance(item, str):
            out.append(parse_spec(item))
            continue
        if not isinstance(item, Mapping):
            raise ImpairError(where, "impair", "a spec string or a table with a key", item)
        if "key" not in item:
            raise ImpairError(where, "key", "a key entry", detail="missing")
        where = f"impair[{i}] (key {item['key']!r})"
        key = _check_key(where, item["key"])
        values = {}
        for name, value in item.items():
            if name == "key":
                continue
            if name not in _OPTIONS:
                raise ImpairError(where, name, f"key or one of {', '.join(_OPTIONS)}", name)
            values[_OPTIONS[name][0]] = _check_value(where, name, value)
        out.append(ImpairSpec(key, **values))
    return out


def _number(v: float) -> str:
    s = repr(v)
    return s[:-2] if s.endswith(".0") else s


def to_text(spec: ImpairSpec) -> str:
    """The canonical text of ``spec``: non-zero options only, in a fixed order, exact numbers;
    ``parse_spec(to_text(spec)) == spec``."""
    opts = [
        f"{name}={_number(getattr(spec, attr))}"
        for name, (attr, _) in _OPTIONS.items()
        if getattr(spec, attr) != 0.0
    ]
    return f"{spec.key}:{','.join(opts)}" if opts else spec.key


def _match(p: list[str], k: list[str], i: int, j: int) -> bool:
    while i < len(p):
        chunk = p[i]
        if chunk == "**":
            while i + 1 < len(p) and p[i + 1] == "**":
                i += 1
            return any(_match(p, k, i + 1, jj) for jj in range(j, len(k) + 1))
        if j == len(k) or not k[j] or (chunk != "*" and chunk != k[j]):
            return False
        i, j = i + 1, j + 1
    return j == len(k)


def matches(pattern: str, relative_key: str) -> bool:
    """Whether key expression ``pattern`` matches the concrete ``relative_key``, chunk by chunk:
    ``*`` matches exactly one non-empty chunk, ``**`` zero or more chunks, others literally."""
    return _match(pattern.split("/"), relative_key.split("/"), 0, 0)


def receiver_seed(seed: int, receiver: str) -> int:
    """A seed for one receiver (e.g. a robot name) derived from the run's ``seed``, so that each
    receiver draws its own losses while the run stays reproducible."""
    digest = hashlib.sha256(f"drho-impair\0{int(seed)}\0{receiver}".encode()).digest()
    return int.from_bytes(digest[:8], "big")


class _Counts:
    __slots__ = ("received", "dropped", "duplicated", "delivered", "delayed", "reordered")

    def __init__(self) -> None:
        for name in self.__slots__:
            setattr(self, name, 0)

    def as_dict(self) -> dict[str, int]:
        return {name: getattr(self, name) for name in self.__slots__}


class _Stream:
    """One concrete key's (or one spec's overflow) random stream and in-order release time."""

    __slots__ = ("spec", "counts", "random", "window_s", "last_s")

    def __init__(self, spec: ImpairSpec, counts: _Counts, seed_text: str) -> None:
        self.spec, self.counts = spec, counts
        digest = hashlib.sha256(seed_text.encode()).digest()
        self.random = random.Random(int.from_bytes(digest[:16], "big")).random
        self.window_s = max(spec.delay_s + spec.jitter_s, REORDER_WINDOW_MIN_S)
        self.last_s = -math.inf

    def draw(self, now_s: float) -> list[float]:
        spec, c, r = self.spec, self.counts, self.random
        # A fixed 8 draws per message whatever the options: common random numbers across configs.
        u_loss, u_dup = r(), r()
        copies = ((r(), r(), r()), (r(), r(), r()))
        c.received += 1
        if u_loss < spec.loss:
            c.dropped += 1
            return []
        n = 2 if u_dup < spec.dup else 1
        c.duplicated += n - 1
        c.delivered += n
        out = []
        for u_jitter, u_reorder, u_hold in copies[:n]:
            t = now_s + spec.delay_s + spec.jitter_s * u_jitter
            if u_reorder < spec.reorder:
                t += self.window_s * u_hold
                c.reordered += 1
            else:
                t = max(t, self.last_s)
                self.last_s = t
            if t > now_s:
                c.delayed += 1
            out.append(t)
        out.sort()
        return out


_UNSEEN = object()


class Impairment:
    """A receiver's impairment: ``specs`` in order (first match wins), seeded by ``seed``.

    ``schedule`` may be called from several threads (a lock guards the draws); the same seed and
    the same sequence of calls per key give the same schedules.
    """

    def __init__(self, specs: Iterable[ImpairSpec], seed: int = 0) -> None:
        self.specs = tuple(specs)
        self.seed = int(seed)
        seen: dict[str, int] = {}
        for i, spec in enumerate(self.specs):
            if not isinstance(spec, ImpairSpec):
                raise ImpairError(f"impair[{i}]", "spec", "an ImpairSpec", spec)
            if spec.key in seen:
                raise ImpairError(
                    f"impair[{i}] {to_text(spec)!r}",
                    "key",
                    "a key not given before",
                    detail=f"impair[{seen[spec.key]}] has key {spec.key!r}, so this never matches",
                )
            seen[spec.key] = i
        self._counts = [_Counts() for _ in self.specs]
        self._shared = [
            _Stream(s, c, f"{self.seed}\0{s.key}\0*shared*")
            for s, c in zip(self.specs, self._counts, strict=True)
        ]
        self._keys: dict[str, _Stream | None] = {}
        self._lock = threading.Lock()

    def spec_for(self, relative_key: str) -> ImpairSpec | None:
        """The first spec matching ``relative_key``, or None."""
        return next((s for s in self.specs if matches(s.key, relative_key)), None)

    def _resolve(self, relative_key: str) -> _Stream | None:
        with self._lock:
            stream = self._keys.get(relative_key, _UNSEEN)
            if stream is not _UNSEEN:
                return stream
            i = next((i for i, s in enumerate(self.specs) if matches(s.key, relative_key)), None)
            if len(self._keys) >= MAX_KEYS:
                return None if i is None else self._shared[i]
            if i is not None:
                spec = self.specs[i]
                stream = _Stream(spec, self._counts[i], f"{self.seed}\0{spec.key}\0{relative_key}")
            else:
                stream = None
            self._keys[relative_key] = stream
            return stream

    def schedule(self, relative_key: str, now_s: float) -> list[float]:
        """Release times (s, on ``now_s``'s clock) of the copies of one message received on
        ``relative_key`` at ``now_s``, ascending: ``[]`` if lost, two if duplicated, and
        ``[now_s]`` for a key that no spec matches."""
        stream = self._keys.get(relative_key, _UNSEEN)
        if stream is _UNSEEN:
            stream = self._resolve(relative_key)
        if stream is None:
            return [now_s]
        with self._lock:
            return stream.draw(now_s)

    def stats(self) -> dict[str, dict[str, int]]:
        """Counters per spec, keyed by ``to_text(spec)``: messages ``received`` and ``dropped``,
        messages ``duplicated``, copies ``delivered`` (scheduled), copies ``delayed`` (released
        after their arrival) and copies ``reordered`` (held back). JSON-able."""
        with self._lock:
            return {to_text(s): c.as_dict() for s, c in zip(self.specs, self._counts, strict=True)}


class DelayLine:
    """Calls ``deliver(payload)`` at each payload's release time, from one daemon worker thread.

    ``clock``: seconds, the clock that release times are on (``time.monotonic`` by default; pass
    ``line.clock()`` as ``now_s`` to ``Impairment.schedule``). The worker re-reads the clock at
    least every ``MAX_WAIT_S``, so an injected clock that jumps is followed. Payloads with equal
    release times are delivered in the order they were put. ``max_pending``: items held at most.
    Exceptions from ``deliver`` are counted (``errors``, ``last_error``), passed to ``on_error``
    if given, and never stop the line.
    """

    def __init__(
        self,
        deliver: Callable[[object], object],
        clock: Callable[[], float] = time.monotonic,
        max_pending: int = DEFAULT_MAX_PENDING,
        name: str = "impair",
        on_error: Callable[[BaseException], object] | None = None,
    ) -> None:
        if max_pending < 1:
            raise ValueError(f"max_pending: expected >= 1, got {max_pending}")
        self.deliver, self.clock, self.max_pending = deliver, clock, max_pending
        self.name, self.on_error = name, on_error
        self._cond = threading.Condition()
        self._heap: list[tuple[float, int, object]] = []
        self._seq = 0
        self._busy = False
        self._closed = False
        self._thread: threading.Thread | None = None
        self.delivered = 0  # deliver calls, immediate ones included
        self.immediate = 0  # delivered in the caller's thread
        self.overflow = 0  # dropped: the line was full
        self.dropped_closed = 0  # dropped: pending at close, or put after close
        self.errors = 0
        self.last_error: str | None = None

    @property
    def pending(self) -> int:
        with self._cond:
            return len(self._heap)

    def put(self, release_s: float, payload: object) -> bool:
        """Deliver ``payload`` at ``release_s`` (s, on ``clock``): right now in the caller's
        thread if it is due and nothing is pending, else from the worker. False if dropped (the
        line is full or closed)."""
        with self._cond:
            if self._closed:
                self.dropped_closed += 1
                return False
            if not self._heap and not self._busy and release_s <= self.clock():
                self.delivered += 1
                self.immediate += 1
            else:
                if len(self._heap) >= self.max_pending:
                    self.overflow += 1
                    return False
                self._seq += 1
                heapq.heappush(self._heap, (release_s, self._seq, payload))
                if self._thread is None:
                    self._thread = threading.Thread(
                        target=self._run, name=f"drho-delayline-{self.name}", daemon=True
                    )
                    self._thread.start()
                elif self._heap[0][1] == self._seq:
                    self._cond.notify()  # the worker sleeps until a later item
                return True
        self._call(payload)
        return True

    def _call(self, payload: object) -> None:
        try:
            self.deliver(payload)
        except Exception as e:
            with self._cond:
                self.errors += 1
                self.last_error = repr(e)
            if self.on_error is not None:
                try:
                    self.on_error(e)
                except Exception:
                    pass  # a failing error hook must not stop the line either

    def _run(self) -> None:
        with self._cond:
            while not self._closed:
                if not self._heap:
                    self._cond.wait()
                    continue
                now = self.clock()
                first = self._heap[0][0]
                if first > now:
                    self._cond.wait(min(first - now, MAX_WAIT_S))
                    continue
                due = []
                while self._heap and self._heap[0][0] <= now:
                    due.append(heapq.heappop(self._heap)[2])
                self._busy = True
                self._cond.release()
                done = 0
                try:
                    for payload in due:
                        if self._closed:
                            break
                        self._call(payload)
                        done += 1
                finally:
                    self._cond.acquire()
                    self._busy = False
                    self.delivered += done
                    self.dropped_closed += len(due) - done

    def close(self, timeout_s: float = 1.0) -> bool:
        """Stop the worker and drop (and count) what is pending; later puts are dropped too.
        Waits up to ``timeout_s`` (s) for the worker; True if it has stopped."""
        with self._cond:
            if not self._closed:
                self._closed = True
                self.dropped_closed += len(self._heap)
                self._heap.clear()
                self._cond.notify_all()
            thread = self._thread
        if thread is None or thread is threading.current_thread():
            return True
        thread.join(timeout_s)
        return not thread.is_alive()

    def stats(self) -> dict[str, int]:
        """Counters (JSON-able): delivered, immediate, overflow, dropped_closed, errors, pending."""
        with self._cond:
            return {
                "delivered": self.delivered,
                "immediate": self.immediate,
                "overflow": self.overflow,
                "dropped_closed": self.dropped_closed,
                "errors": self.errors,
                "pending": len(self._heap),
            }


def add_impair_args(p) -> None:
    """The ``--impair``, ``--impair-config`` and ``--impair-seed`` flags of every receiver."""
    p.add_argument(
        "--impair",
        action="append",
        default=[],
        metavar="SPEC",
        help="impair received messages: 'KEY:delay=S,jitter=S,loss=P,dup=P,reorder=P', KEY "
        "relative to drho/<ns>/ with * and ** (e.g. 'fleet/state:delay=0.3,loss=0.2'); "
        "repeatable, the first matching spec wins (default: none)",
    )
    p.add_argument(
        "--impair-config",
        default=None,
        metavar="FILE",
        help="TOML file with impair = [...] specs (strings or tables), applied after --impair",
    )
    p.add_argument(
        "--impair-seed",
        type=int,
        default=0,
        metavar="N",
        help="seed of the impairment draws; each receiver derives its own (default: 0)",
    )


def specs_from_args(args) -> list[ImpairSpec]:
    """The specs of ``--impair`` then ``--impair-config``; ``ImpairError`` names what is wrong."""
    import tomllib

    specs = parse_specs(args.impair or ())
    if args.impair_config:
        try:
            with open(args.impair_config, "rb") as f:
                data = tomllib.load(f)
        except OSError as exc:
            raise ImpairError(
                args.impair_config, "file", "a readable TOML file", detail=str(exc)
            ) from None
        except tomllib.TOMLDecodeError as exc:
            raise ImpairError(args.impair_config, "file", "valid TOML", detail=str(exc)) from None
        try:
            specs += parse_config(data)
        except ImpairError as exc:
            where = f"{args.impair_config}: {exc.where}"
            raise ImpairError(where, exc.field or "impair", exc.expected, exc.got) from None
    keys = [s.key for s in specs]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise ImpairError(
            "impair", "key", "each key once", dup[0], detail=f"{dup[0]!r} could never match twice"
        )
    return specs


def impair_argv(args) -> list[str]:
    """The same flags again, for a process that starts receivers (``launch`` -> agents)."""
    out = []
    for text in args.impair or ():
        out += ["--impair", text]
    if args.impair_config:
        out += ["--impair-config", str(args.impair_config)]
    if args.impair_seed:
        out += ["--impair-seed", str(args.impair_seed)]
    return out
