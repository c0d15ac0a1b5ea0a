"""Importer of ROS 1 and ROS 2 bags into the generic format (docs/data_format.md, "ROS bags").

Reads a ROS 1 ``.bag`` file or a ROS 2 bag (its folder, a ``.db3`` or an ``.mcap`` file) with
the pure-Python ``rosbags`` library (``pip install nrio[rosbag]``). A *mapping* (a dict, usually
a YAML file: a shipped one in ``nrio/resources/rosbag_mappings/`` or any path) says which topics
hold the ranges, the IMU and the ground truth and which message fields to read:

- ``ranges``: a list of sources, each ``{topic, kind, ...}``; ``kind: per_range`` reads one
  range per message (fields ``anchor_id``, ``range``, optional ``anchor_position`` and
  ``tag_id``); ``kind: array`` reads a list of ranges per message (``range`` is an array field,
  ``anchor_id`` an array field or a fixed list of ids, optional ``anchor_position``). Field
  paths are dotted (``pose.position.x``); in an array source a path may cross one array of
  messages (``nodes.dis`` reads ``dis`` of every element of ``nodes``). ``tag`` is a constant
  tag id (default ``"0"``), ``range_scale`` multiplies the ranges (e.g. 0.001 for mm).
- ``imu``: a ``sensor_msgs/Imu`` topic; ``groundtruth``: a ``geometry_msgs/PoseStamped``,
  ``PoseWithCovarianceStamped``, ``TransformStamped`` or ``nav_msgs/Odometry`` topic (found by
  message type; other types name ``position`` and ``orientation`` paths), or a TUM file.
- ``anchors``: the median of each anchor's positions reported in the range messages (default
  when the source has ``anchor_position``), a YAML (``id: [x, y, z]``) or CSV
  (``anchor_id,x,y,z``) file, or an inline dict; ``tags``: tag id -> lever arm ``[x, y, z]``.
- ``meta``: copied into meta.yaml; ``stamp``: ``auto`` (the header stamp where the message has
  a header, else the bag's receive time), ``header``, ``bag`` or a field path to a time;
  ``time``: ``relative`` (seconds since the earliest sample, the origin kept in meta.yaml as
  ``time_origin_ns``) or ``absolute``; ``msg_types``: ``.msg`` texts of non-standard message
  types, used where the bag carries no definition of its own; ``typestore``: the rosbags store
  of standard types for bags without definitions (default ``ros2_humble``; ROS 1 bags always
  carry theirs).

Every distinct range timestamp becomes one step (asynchronous radios give one range per step).
Ranges that are not finite and > 0 (or are implausible, > 1 km) and duplicated measurements
are dropped and counted in the `DataReport` logged for the bag (its "line" is the range's
1-based index in time order). IMU and ground-truth samples are sorted by time; repeated times
and non-finite samples are dropped with a warning in the report. Every other problem raises a
`DataFormatError` naming the bag (or the mapping), the topic and the field.

The bag is read in one pass, keeping each topic's raw messages. Where the fields read are numbers
or strings behind numbers, strings, fixed arrays, nested messages and number sequences (the
standard IMU, pose and odometry messages, per-range messages), they are decoded for all messages
at once with numpy (`_FastDecoder`, checked against rosbags' deserializer on a sample of the
messages); other messages are deserialized one by one.
"""

from __future__ import annotations

import keyword
from collections.abc import Callable
from dataclasses import dataclass, field
from decimal import Decimal, InvalidOperation
from operator import attrgetter
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml

from nrio.data.errors import DataFormatError
from nrio.data.folder import _read_points, invalid_ranges, write_sequence
from nrio.data.report import DataReport
from nrio.data.sequence import Meta, Sequence

MAPPINGS_DIR = Path(__file__).resolve().parents[2] / "resources" / "rosbag_mappings"
INSTALL_HINT = "reading ROS bags needs the rosbags library: pip install 'nrio[rosbag]'"
NS = 1_000_000_000

TOP_KEYS = {
    "msg_types",
    "typestore",
    "stamp",
    "time",
    "ranges",
    "imu",
    "groundtruth",
    "anchors",
    "tags",
    "meta",
}
RANGE_KEYS = {
    "topic",
    "kind",
    "stamp",
    "range",
    "anchor_id",
    "anchor_position",
    "tag_id",
    "tag",
    "range_scale",
}
IMU_KEYS = {"topic", "stamp", "linear_acceleration", "angular_velocity"}
GT_KEYS = {"topic", "file", "stamp", "position", "orientation"}
KINDS = ("per_range", "array")
TIME_MODES = ("relative", "absolute")
ANCHORS_FROM_MESSAGES = "from_messages"

# Ground-truth message types found by type: (position path, orientation path).
GT_TYPES = {
    "geometry_msgs/msg/PoseStamped": ("pose.position", "pose.orientation"),
    "geometry_msgs/msg/PoseWithCovarianceStamped": ("pose.pose.position", "pose.pose.orientation"),
    "geometry_msgs/msg/TransformStamped": ("transform.translation", "transform.rotation"),
    "nav_msgs/msg/Odometry": ("pose.pose.position", "pose.pose.orientation"),
}

_NUMERIC = {
    "bool",
    "byte",
    "char",
    "int8",
    "uint8",
    "int16",
    "uint16",
    "int32",
    "uint32",
    "int64",
    "uint64",
    "float32",
    "float64",
}
_STRINGS = {"string", "wstring"}


# --------------------------------------------------------------------------- mappings
def shipped_mappings() -> list[str]:
    """Names of the mappings shipped in ``nrio/resources/rosbag_mappings/``."""
    return sorted(p.stem for p in MAPPINGS_DIR.glob("*.yaml"))


def load_mapping(name_or_path: str | Path | dict) -> tuple[dict, Path | None]:
    """A mapping dict and its file (relative file paths in it are read from its folder).

    Args:
        name_or_path: a shipped mapping's name (``uwb_range``), a YAML file, or a dict (whose
            relative paths are read from the working directory).

    Raises:
        DataFormatError: no such mapping, or not a YAML mapping.
    """
    if isinstance(name_or_path, dict):
        return dict(name_or_path), None
    path = Path(name_or_path)
    if not path.is_file():
        shipped = MAPPINGS_DIR / f"{name_or_path}.yaml"
        if not shipped.is_file():
            raise DataFormatError(
                path,
                f"no such mapping file, nor a shipped mapping of that name "
                f"(shipped: {shipped_mappings()})",
            )
        path = shipped
    try:
        d = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise DataFormatError(path, f"invalid YAML: {e}") from None
    if not isinstance(d, dict):
        raise DataFormatError(path, "expected a mapping of keys to values")
    return d, path


def _require_rosbags():
    try:
        import rosbags  # noqa: F401
    except ImportError as e:
        raise ModuleNotFoundError(INSTALL_HINT) from e


# ----------------------------------------------------------------------- field paths
@dataclass
class _Leaf:
    """Where a field path leads in a message definition."""

    attrs: list[str]  # python attribute names along the path
    kind: str  # num, str, struct, num_seq, str_seq, struct_seq
    typename: str | None  # the struct's type for struct / struct_seq leaves
    seq_at: int | None  # attrs[:seq_at] is an array of messages that the path crosses
    length: int = 0  # fixed length of an ARRAY leaf (0 otherwise)


class _Fields:
    """Field-path lookups in the message definitions of a typestore."""

    def __init__(self, store, where: str):
        from rosbags.typesys.base import Nodetype

        self.store = store
        self.where = where
        self.nt = Nodetype

    def fields(self, typename: str) -> dict:
        return dict(self.store.fielddefs[typename][1])

    def resolve(self, typename: str, path: str, what: str, cross_arrays: bool) -> _Leaf:
        """Walk ``path`` through ``typename``; raise naming the path, the type and its fields."""
        if not isinstance(path, str) or not path:
            raise DataFormatError(
                self.where, f"{what}: expected a field path (a dotted string), got {path!r}"
            )
        nt = self.nt
        parts = path.split(".")
        cur: str | None = typename
        attrs: list[str] = []
        kind, seq_at, length = "struct", None, 0
        for i, part in enumerate(parts):
            if cur is None:
                raise DataFormatError(
                    self.where,
                    f"{what}: field path {path!r} of message type {typename}: "
                    f"{'.'.join(parts[:i])!r} is a {kind} value without fields",
                )
            fields = self.fields(cur)
            if part not in fields:
                raise DataFormatError(
                    self.where,
                    f"{what}: field path {path!r} does not exist in message type {typename}: "
                    f"{cur} has no field {part!r} (its fields: {sorted(fields)})",
                )
            node, spec = fields[part]
            attrs.append(part + "_" if keyword.iskeyword(part) else part)
            last = i == len(parts) - 1
            if node == nt.NAME:
                cur, kind = spec, "struct"
            elif node == nt.BASE:
                cur, kind = None, _base_kind(spec[0])
            else:  # ARRAY or SEQUENCE
                (sub_node, sub_spec), n = spec
                length = n if node == nt.ARRAY else 0
                if sub_node == nt.BASE:
                    cur, kind = None, _base_kind(sub_spec[0]) + "_seq"
                elif last:
                    cur, kind = sub_spec, "struct_seq"
                elif not cross_arrays or seq_at is not None:
                    raise DataFormatError(
                        self.where,
                        f"{what}: field path {path!r} of message type {typename} crosses the "
                        f"array {'.'.join(parts[: i + 1])!r}"
                        + ("" if cross_arrays else " (only an array source may do that)")
                        + ("" if seq_at is None else " after another array"),
                    )
                else:
                    cur, kind, seq_at = sub_spec, "struct", len(attrs)
        return _Leaf(attrs, kind, cur if kind in ("struct", "struct_seq") else None, seq_at, length)

    def has_fields(self, typename: str | None, names: tuple[str, ...]) -> bool:
        return typename is not None and all(n in self.fields(typename) for n in names)


def _base_kind(t: str) -> str:
    if t in _STRINGS:
        return "str"
    if t in _NUMERIC:
        return "num"
    return t


# A getter is a dotted attribute path (gathered into one attrgetter per message) or a callable.
Getter = str | Callable[[Any], Any]


@dataclass
class _Value:
    """One value read from each message: its getters and how to turn their columns into data."""

    getters: list[Getter]
    finish: Callable[[list], Any]


def _scalar(leaf: _Leaf, sub: tuple[str, ...] = ()) -> list[Getter]:
    """Getters of ``leaf`` (plus sub-fields); a crossed array gives lists per message."""
    if leaf.seq_at is None and leaf.kind != "struct_seq":
        base = ".".join(leaf.attrs)
        return [f"{base}.{s}" if s else base for s in (sub or ("",))]
    cut = len(leaf.attrs) if leaf.kind == "struct_seq" else leaf.seq_at
    outer = attrgetter(".".join(leaf.attrs[:cut]))
    rest = leaf.attrs[cut:]
    out = []
    for s in sub or ("",):
        inner = ".".join([*rest, s] if s else rest)
        if inner:
            g = attrgetter(inner)
            out.append(lambda m, o=outer, g=g: [g(e) for e in o(m)])
        else:
            out.append(lambda m, o=outer: list(o(m)))
    return out


def _is_listy(leaf: _Leaf) -> bool:
    return leaf.seq_at is not None or leaf.kind.endswith("_seq")


class _Fixed(list):
    """A fixed list of anchor ids given by the mapping (one per entry of each range array)."""


def _per_message_lists(cols: list) -> tuple[np.ndarray, list[np.ndarray]]:
    """Lengths of each message's lists (checked equal across ``cols``) and the flat columns."""
    lens = np.array([len(x) for x in cols[0]], dtype=np.int64)
    for c in cols[1:]:
        if not np.array_equal([len(x) for x in c], lens):
            raise _LengthMismatch()
    return lens, [_concat(c, int(lens.sum())) for c in cols]


class _LengthMismatch(Exception):
    pass


class _Compiler:
    """Compiles the value specs of one topic's message type into getters.

    A per-message value finishes as an array with one entry (or row) per message; in an array
    source (``array``) as ``(lengths, flat)``: each message's number of entries and the entries
    of all messages one after another.
    """

    def __init__(self, fields: _Fields, typename: str, topic: str, array: bool):
        self.f = fields
        self.typename = typename
        self.topic = topic
        self.array = array

    def what(self, key: str) -> str:
        return f"topic {self.topic!r} ({self.typename}), key {key!r}"

    def error(self, key: str, message: str) -> DataFormatError:
        return DataFormatError(self.f.where, f"{self.what(key)}: {message}")

    def leaf(self, key: str, path) -> _Leaf:
        leaf = self.f.resolve(self.typename, path, self.what(key), cross_arrays=self.array)
        if _is_listy(leaf) != self.array:
            raise self.error(
                key,
                f"field {path!r} is "
                + (
                    "a single value; an array source needs an array field"
                    if self.array
                    else "an array; a per_range source needs one value per message"
                ),
            )
        return leaf

    def _finish(self, key: str, convert: Callable[[list], Any]) -> Callable[[list], Any]:
        if not self.array:
            return convert

        def finish(cols):
            try:
                lens, flat = _per_message_lists(cols)
            except _LengthMismatch:
                raise self.error(key, "its x, y and z arrays differ in length") from None
            return lens, convert(flat)

        return finish

    def number(self, key: str, path) -> _Value:
        leaf = self.leaf(key, path)
        if leaf.kind not in ("num", "num_seq"):
            raise self.error(key, f"field {path!r} is not a number ({leaf.kind})")
        return _Value(_scalar(leaf), self._finish(key, lambda c: _floats(c[0])))

    def ident(self, key: str, spec) -> _Value:
        if self.array and isinstance(spec, list):  # a fixed list of ids, one per array entry
            ids = _Fixed(_ids(np.array(spec, dtype=object)))
            return _Value([], lambda cols, ids=ids: ids)
        leaf = self.leaf(key, spec)
        if leaf.kind not in ("num", "str", "num_seq", "str_seq"):
            raise self.error(key, f"field {spec!r} is not an id (a number or a string)")
        return _Value(_scalar(leaf), self._finish(key, lambda c: _ids(c[0])))

    def xyz(self, key: str, spec) -> _Value:
        """A position: a Point-like message, a numeric 3-vector, or three field paths."""
        if isinstance(spec, list):
            if len(spec) != 3:
                raise self.error(key, f"expected 3 field paths (x, y, z), got {spec}")
            getters = [g for p in spec for g in self.number(key, p).getters]
            return _Value(getters, self._finish(key, _xyz_columns))
        leaf = self.f.resolve(self.typename, spec, self.what(key), cross_arrays=self.array)
        if leaf.kind in ("struct", "struct_seq") and self.f.has_fields(
            leaf.typename, ("x", "y", "z")
        ):
            if _is_listy(leaf) != self.array:
                raise self.error(
                    key,
                    f"field {spec!r} is "
                    + (
                        "a single point; an array source needs an array of points"
                        if self.array
                        else "an array; a per_range source needs one point per message"
                    ),
                )
            return _Value(_scalar(leaf, ("x", "y", "z")), self._finish(key, _xyz_columns))
        if not self.array and leaf.kind == "num_seq" and leaf.seq_at is None:
            if leaf.length and leaf.length < 3:
                raise self.error(key, f"field {spec!r} holds {leaf.length} values, not 3")
            return _Value(_scalar(leaf), lambda c, key=key: self._vectors(key, spec, c[0]))
        raise self.error(
            key,
            f"field {spec!r} is neither "
            + ("an array of points" if self.array else "a point (fields x, y, z)")
            + ("" if self.array else ", nor a numeric 3-vector")
            + ", nor a list of three field paths",
        )

    def _vectors(self, key: str, spec, col) -> np.ndarray:
        arr = [np.asarray(v, dtype=np.float64) for v in col]
        if any(len(a) < 3 for a in arr):
            raise self.error(key, f"field {spec!r} has fewer than 3 values in some message")
        return np.stack([a[:3] for a in arr]) if arr else np.zeros((0, 3))

    def struct(self, key: str, path, names: tuple[str, ...]) -> _Value:
        leaf = self.f.resolve(self.typename, path, self.what(key), cross_arrays=False)
        if leaf.kind != "struct" or not self.f.has_fields(leaf.typename, names):
            raise self.error(key, f"field {path!r} is not a message with fields {list(names)}")
        return _Value(_scalar(leaf, names), _xyz_columns)

    def stamp(self, mode: str) -> tuple[_Value | None, str]:
        """The header (or given) time of each message, or None for the bag's receive time."""
        if mode == "bag":
            return None, "bag"
        if mode in ("auto", "header"):
            if "header" not in self.f.fields(self.typename):
                if mode == "header":
                    raise self.error(
                        "stamp",
                        f"stamp is 'header' but {self.typename} has no header field "
                        "(use stamp: bag)",
                    )
                return None, "bag"
            path = "header.stamp"
        else:
            path = mode
        v = self.struct("stamp", path, ("sec", "nanosec"))
        return _Value(v.getters, _stamp_ns), mode


def _floats(col) -> np.ndarray:
    return np.asarray(col, dtype=np.float64).reshape(-1)


def _xyz_columns(cols: list) -> np.ndarray:
    return np.column_stack([_floats(c) for c in cols])


def _stamp_ns(cols: list) -> np.ndarray:
    sec = np.asarray(cols[0], dtype=np.int64)
    nsec = np.asarray(cols[1], dtype=np.int64)
    return sec * NS + nsec


# ----------------------------------------------------------------------------- topics
@dataclass
class _Topic:
    """The raw messages of one topic and the values read from them (for one or several uses)."""

    topic: str
    msgtype: str
    values: dict[str, _Value]
    stamp_mode: str
    bag_t: list[int] = field(default_factory=list)
    buf: bytearray = field(default_factory=bytearray)  # the raw messages one after another
    sizes: list[int] = field(default_factory=list)
    getters: list[Getter] = field(default_factory=list)
    slices: dict[str, slice] = field(default_factory=dict)
    vectorised: bool = False  # whether the fast decoder read the values

    def __post_init__(self) -> None:
        for k, v in self.values.items():
            self.slices[k] = slice(len(self.getters), len(self.getters) + len(v.getters))
            self.getters += v.getters

    def getter(self) -> Callable[[Any], tuple]:
        """One call per message: the tuple of all getters' values."""
        getters = self.getters
        if not getters:
            return lambda m: ()
        if all(isinstance(g, str) for g in getters):
            g = attrgetter(*getters)
            return g if len(getters) > 1 else (lambda m, g=g: (g(m),))
        gs = [attrgetter(g) if isinstance(g, str) else g for g in getters]
        return lambda m, gs=gs: tuple(g(m) for g in gs)

    def decode(self, store, cdr: bool) -> list:
        """The getters' columns: vectorised where the layout allows, else message by message."""
        starts = np.zeros(len(self.sizes) + 1, dtype=np.int64)
        np.cumsum(self.sizes, out=starts[1:])
        deserialize = store.deserialize_cdr if cdr else store.deserialize_ros1
        get = self.getter()
        view = memoryview(self.buf)

        def message(i: int) -> tuple:
            return get(deserialize(view[starts[i] : starts[i + 1]], self.msgtype))

        if self.getters and all(isinstance(g, str) for g in self.getters):
            try:
                dec = _FastDecoder(store, self.msgtype, self.getters, cdr)
                cols = dec.decode(np.frombuffer(self.buf, dtype=np.uint8), starts)
            except _Unsupported:
                cols = None
            n = len(self.sizes)
            if cols is not None and all(
                _same(message(i), tuple(c[i] for c in cols))
                for i in sorted({*range(min(n, 8)), *np.linspace(0, n - 1, 24).astype(int)})
            ):
                self.vectorised = True
                return cols
        rows = [message(i) for i in range(len(self.sizes))]
        return [list(c) for c in zip(*rows, strict=True)] if rows else [[] for _ in self.getters]

    def columns(self, store, cdr: bool) -> dict[str, Any]:
        """Each value's finished data, plus ``"bag_ns"``: each message's receive time."""
        cols = self.decode(store, cdr)
        out = {k: v.finish(list(cols[self.slices[k]])) for k, v in self.values.items()}
        out["bag_ns"] = np.asarray(self.bag_t, dtype=np.int64)
        self.buf = bytearray()
        return out


def _same(a: tuple, b: tuple) -> bool:
    """Whether two rows of values are equal (NaN equal to NaN)."""
    for x, y in zip(a, b, strict=True):
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if not np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True):
                return False
        elif isinstance(x, str) or isinstance(y, str):
            if str(x) != str(y):
                return False
        elif not (x == y or (x != x and y != y)):
            return False
    return True


# ---------------------------------------------------------------- vectorised decoding
class _Unsupported(Exception):
    """A layout the vectorised decoder does not handle: the messages are deserialized."""


_SIZES = {
    "bool": "u1",
    "byte": "u1",
    "char": "u1",
    "int8": "i1",
    "uint8": "u1",
    "int16": "<i2",
    "uint16": "<u2",
    "int32": "<i4",
    "uint32": "<u4",
    "int64": "<i8",
    "uint64": "<u8",
    "float32": "<f4",
    "float64": "<f8",
}
MAX_VECTORISED_STRING = 256  # bytes: longer strings are read message by message


class _FastDecoder:
    """Reads scalar fields of many raw messages of one type at once, with numpy.

    A plan of the fields up to the last one needed is walked for all messages together: every
    message's read position is one entry of a vector, advanced by fixed sizes, by the lengths
    of strings and sequences read from the data, and (CDR) aligned. Handles numbers and
    strings as wanted fields and skips numbers, strings, fixed arrays, nested messages and
    sequences of numbers; anything else raises `_Unsupported`.
    """

    def __init__(self, store, typename: str, paths: list[str], cdr: bool):
        from rosbags.typesys.base import Nodetype

        self.nt = Nodetype
        self.store = store
        self.cdr = cdr
        self.wanted = set(paths)
        self.ops: list[tuple] = []
        self._left = set(paths)
        self._order = list(paths)
        self._plan(typename, "")
        if self._left:
            raise _Unsupported(f"fields {sorted(self._left)} not found")

    def _plan(self, typename: str, prefix: str) -> None:
        nt = self.nt
        for name, (node, spec) in self.store.fielddefs[typename][1]:
            if not self._left:
                return
            key = prefix + (name + "_" if keyword.iskeyword(name) else name)
            if node == nt.BASE:
                self._base(spec[0], key)
            elif node == nt.NAME:
                self._plan(spec, key + ".")
            elif node == nt.ARRAY and spec[0][0] == nt.BASE and spec[0][1][0] in _SIZES:
                dt, n = np.dtype(_SIZES[spec[0][1][0]]), spec[1]
                if key in self.wanted:  # a fixed array of numbers: one row per message
                    self._left.discard(key)
                    self.ops.append(("arr", dt, n, key))
                else:
                    self.ops.append(("skip", dt.itemsize, n * dt.itemsize))
            elif any(w.startswith(key + ".") or w == key for w in self._left):
                raise _Unsupported(f"wanted field inside the array {key}")
            elif node == nt.ARRAY:
                (sub_node, sub_spec), n = spec
                for _ in range(n):
                    if sub_node == nt.BASE:
                        self._base(sub_spec[0], None)
                    else:
                        self._plan(sub_spec, "\0")  # no wanted field has this prefix
            else:  # SEQUENCE
                (sub_node, sub_spec), _ = spec
                if sub_node != nt.BASE or sub_spec[0] not in _SIZES:
                    raise _Unsupported(f"sequence {key} of variable-size elements")
                self.ops.append(("seq", np.dtype(_SIZES[sub_spec[0]]).itemsize))

    def _base(self, t: str, key: str | None) -> None:
        want = key if key in self.wanted else None
        if want is not None:
            self._left.discard(want)
        if t in _STRINGS:
            if t != "string":
                raise _Unsupported("wide strings")
            self.ops.append(("str", want))
        elif t in _SIZES:
            self.ops.append(("num", np.dtype(_SIZES[t]), want))
        else:
            raise _Unsupported(f"type {t}")

    def decode(self, buf: np.ndarray, starts: np.ndarray) -> list[np.ndarray]:
        """The wanted fields' values of the messages ``buf[starts[i]:starts[i + 1]]``."""
        base, end = starts[:-1], starts[1:]
        if self.cdr:
            if len(base) and (buf[np.minimum(base + 1, len(buf) - 1)] != 1).any():
                raise _Unsupported("not little-endian CDR")
            base = base + 4
        off = np.zeros(len(base), dtype=np.int64)
        out: dict[str, np.ndarray] = {}

        def align(a: int) -> None:
            if self.cdr and a > 1:
                off[:] = (off + a - 1) & -a

        def read(dt: np.dtype, count: int = 1) -> np.ndarray:
            pos = base + off
            n = dt.itemsize * count
            if (pos + n > end).any():
                raise _Unsupported("message shorter than its layout")
            b = np.ascontiguousarray(buf[pos[:, None] + np.arange(n)]).view(dt)
            return b.reshape(-1) if count == 1 else b.reshape(-1, count)

        for op in self.ops:
            if op[0] == "num":
                _, dt, key = op
                align(dt.itemsize)
                if key is not None:
                    out[key] = read(dt)
                off += dt.itemsize
            elif op[0] == "str":
                align(4)
                n = read(np.dtype("<u4")).astype(np.int64)
                off += 4
                if op[1] is not None:
                    out[op[1]] = self._strings(buf, base + off, n - 1 if self.cdr else n, end)
                off += n
            elif op[0] == "arr":
                _, dt, n, key = op
                align(dt.itemsize)
                out[key] = read(dt, n)
                off += n * dt.itemsize
            elif op[0] == "skip":  # a fixed array of numbers
                align(op[1])
                off += op[2]
            else:  # a sequence of numbers: its count, then the elements
                align(4)
                n = read(np.dtype("<u4")).astype(np.int64)
                off += 4
                size = op[1]
                if self.cdr and size > 1:
                    off[:] = np.where(n > 0, (off + size - 1) & -size, off)
                off += n * size
        return [out[p] for p in self._order]

    @staticmethod
    def _strings(buf: np.ndarray, pos: np.ndarray, n: np.ndarray, end: np.ndarray) -> np.ndarray:
        if len(n) and (n.min() < 0 or (pos + n > end).any()):
            raise _Unsupported("bad string length")
        width = int(n.max()) if len(n) else 0
        if width > MAX_VECTORISED_STRING:
            raise _Unsupported("long strings")
        if width == 0:
            return np.full(len(n), "", dtype=object)
        idx = pos[:, None] + np.arange(width)
        b = np.where(np.arange(width) < n[:, None], buf[np.minimum(idx, len(buf) - 1)], 0)
        raw = np.ascontiguousarray(b.astype(np.uint8)).view(f"S{width}").reshape(-1)
        uniq, inv = np.unique(raw, return_inverse=True)
        names = np.array([u.decode("utf-8", errors="replace") for u in uniq], dtype=object)
        return names[inv.reshape(-1)]


# --------------------------------------------------------------------------- the bag
@dataclass
class _Data:
    """What the bag gave, times in integer nanoseconds."""

    r_ns: np.ndarray
    r_tag: np.ndarray
    r_anchor: np.ndarray
    r_range: np.ndarray
    r_pos: np.ndarray | None  # [n, 3] reported anchor positions (NaN where not reported)
    imu_ns: np.ndarray | None = None
    imu: np.ndarray | None = None
    gt_ns: np.ndarray | None = None
    gt: np.ndarray | None = None
    warnings: list[str] = field(default_factory=list)


def _check_keys(where, d: dict, allowed: set, what: str) -> None:
    if not isinstance(d, dict):
        raise DataFormatError(where, f"{what}: expected a mapping of keys to values, got {d!r}")
    unknown = sorted(set(d) - allowed)
    if unknown:
        raise DataFormatError(where, f"{what}: unknown key(s) {unknown} (known: {sorted(allowed)})")


def _typestore(where, mapping: dict, is_ros2: bool):
    from rosbags.typesys import Stores, TypesysError, get_types_from_msg, get_typestore

    name = mapping.get("typestore", "ros2_humble" if is_ros2 else "ros1_noetic")
    try:
        store = get_typestore(Stores(str(name).lower()))
    except ValueError:
        raise DataFormatError(
            where, f"unknown typestore {name!r} (known: {[s.value for s in Stores]})"
        ) from None
    msg_types = mapping.get("msg_types") or {}
    if not isinstance(msg_types, dict):
        raise DataFormatError(where, "msg_types: expected type name -> .msg text")
    typs: dict = {}
    for name, text in msg_types.items():
        tname = _normalize_type(str(name))
        try:
            typs.update(get_types_from_msg(str(text), tname))
        except Exception as e:  # the parser raises several kinds
            raise DataFormatError(where, f"msg_types: cannot parse {name!r}: {e}") from None
    if typs:
        try:
            store.register(typs)
        except TypesysError as e:
            raise DataFormatError(where, f"msg_types: {e}") from None
    return store


def _normalize_type(name: str) -> str:
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


def _dependencies(store, names: set[str]) -> set[str]:
    """``names`` and every message type they contain, in ``store``."""
    from rosbags.typesys.base import Nodetype

    out, todo = set(), list(names)
    while todo:
        n = todo.pop()
        if n in out or n not in store.fielddefs:
            continue
        out.add(n)
        for _, (node, spec) in store.fielddefs[n][1]:
            if node == Nodetype.NAME:
                todo.append(spec)
            elif node in (Nodetype.ARRAY, Nodetype.SEQUENCE) and spec[0][0] == Nodetype.NAME:
                todo.append(spec[0][1])
    return out


def _fill_types(reader, store, msgtypes: set[str]) -> None:
    """Register in the reader's typestore the types the bag does not define (from ``store``)."""
    have = reader.typestore.fielddefs
    missing = {t for t in msgtypes if t not in have}
    if not missing:
        return
    need = {t: store.fielddefs[t] for t in _dependencies(store, missing) if t not in have}
    if need:
        reader.typestore.register(need)


def _read_bag(bag: Path, mapping: dict, base: Path | None, where) -> _Data:
    """Read the mapped topics of ``bag`` in one pass; ``where`` names the mapping in errors."""
    _require_rosbags()
    from rosbags.highlevel import AnyReader, AnyReaderError

    if not bag.exists():
        raise DataFormatError(bag, "bag not found")
    try:
        reader = AnyReader([bag])
    except Exception as e:  # rosbags raises several kinds for files that are no bags
        raise DataFormatError(bag, f"cannot open as a ROS bag: {e}") from None
    store = _typestore(where, mapping, reader.is2)
    reader.default_typestore = store
    try:
        reader.open()
    except AnyReaderError as e:
        raise DataFormatError(bag, f"cannot open as a ROS bag: {e}") from None
    try:
        return _read_open(bag, reader, store, mapping, base, where)
    finally:
        reader.close()


def _topic_type(bag, reader, topic) -> tuple[str, list]:
    if not isinstance(topic, str) or not topic:
        raise DataFormatError(bag, f"expected a topic name, got {topic!r}")
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        topics = {c.topic: c.msgtype for c in sorted(reader.connections, key=lambda c: c.topic)}
        raise DataFormatError(
            bag, f"topic {topic!r} is not in the bag; its topics: {topics or 'none'}"
        )
    types = sorted({c.msgtype for c in conns})
    if len(types) > 1:
        raise DataFormatError(bag, f"topic {topic!r} carries several message types {types}")
    return types[0], conns


def _read_open(bag: Path, reader, store, mapping: dict, base, where) -> _Data:
    bag_topics = {c.topic for c in reader.connections}
    default_stamp = mapping.get("stamp", "auto")
    used: dict[str, list[tuple[str, dict]]] = {}  # topic -> [(use, spec)]

    sources = mapping.get("ranges")
    if not sources:
        raise DataFormatError(where, "key 'ranges' (a list of range sources) is required")
    if isinstance(sources, dict):
        sources = [sources]
    if not isinstance(sources, list):
        raise DataFormatError(where, f"ranges: expected a list of sources, got {sources!r}")
    for i, s in enumerate(sources):
        _check_keys(where, s, RANGE_KEYS, f"ranges[{i}]")
        if "topic" not in s:
            raise DataFormatError(where, f"ranges[{i}]: key 'topic' is required")
        used.setdefault(s["topic"], []).append((f"ranges{i}", s))
    imu = mapping.get("imu")
    if imu is not None:
        imu = {"topic": imu} if isinstance(imu, str) else imu
        _check_keys(where, imu, IMU_KEYS, "imu")
        if "topic" not in imu:
            raise DataFormatError(where, "imu: key 'topic' is required")
        used.setdefault(imu["topic"], []).append(("imu", imu))
    gt = mapping.get("groundtruth")
    gt_file = None
    if gt is not None:
        if isinstance(gt, str):
            gt = {"topic": gt} if gt in bag_topics else {"file": gt}
        _check_keys(where, gt, GT_KEYS, "groundtruth")
        if ("topic" in gt) == ("file" in gt):
            raise DataFormatError(where, "groundtruth: give either 'topic' or 'file'")
        if "topic" in gt:
            used.setdefault(gt["topic"], []).append(("gt", gt))
        else:
            gt_file = _resolve_path(gt["file"], base)
            if not gt_file.is_file():
                raise DataFormatError(
                    gt_file,
                    "ground-truth TUM file not found (nor is it a topic of the bag: "
                    f"{sorted(bag_topics)})",
                )

    fields = _Fields(reader.typestore, bag)
    topics: dict[str, _Topic] = {}
    conns = []
    types = {}
    for topic in used:
        types[topic], c = _topic_type(bag, reader, topic)
        conns += c
    try:
        _fill_types(reader, store, set(types.values()))
    except Exception as e:  # a conflicting definition in msg_types
        raise DataFormatError(where, f"msg_types: {e}") from None
    for topic, uses in used.items():
        typename = types[topic]
        if typename not in reader.typestore.fielddefs:
            raise DataFormatError(
                bag,
                f"topic {topic!r}: message type {typename} has no definition in the bag nor in "
                "the typestore; add its .msg text under msg_types in the mapping",
            )
        values: dict[str, _Value] = {}
        modes = set()
        for use, spec in uses:
            array = use.startswith("ranges") and spec.get("kind", "per_range") == "array"
            comp = _Compiler(fields, typename, topic, array)
            stamp, mode = comp.stamp(str(spec.get("stamp", default_stamp)))
            modes.add(mode)
            if stamp is not None:
                values["stamp"] = stamp
            for k, v in _compile_use(comp, use, spec, where).items():
                values[f"{use}.{k}"] = v
        if len(modes) > 1:
            raise DataFormatError(where, f"topic {topic!r} is used with different stamps {modes}")
        topics[topic] = _Topic(topic, typename, values, modes.pop())

    _pass(bag, reader, conns, topics)
    return _assemble(bag, topics, used, gt_file, reader.typestore, reader.is2)


def _compile_use(comp: _Compiler, use: str, spec: dict, where) -> dict[str, _Value]:
    if use == "imu":
        return {
            "acc": comp.struct(
                "linear_acceleration",
                spec.get("linear_acceleration", "linear_acceleration"),
                tuple("xyz"),
            ),
            "gyro": comp.struct(
                "angular_velocity", spec.get("angular_velocity", "angular_velocity"), tuple("xyz")
            ),
        }
    if use == "gt":
        default = GT_TYPES.get(comp.typename)
        if default is None and not ("position" in spec and "orientation" in spec):
            raise DataFormatError(
                where,
                f"groundtruth: topic {comp.topic!r} has message type {comp.typename}, which is "
                f"not one of {sorted(GT_TYPES)}; give 'position' and 'orientation' field paths",
            )
        pos = spec.get("position", default[0] if default else None)
        quat = spec.get("orientation", default[1] if default else None)
        return {
            "pos": comp.struct("position", pos, tuple("xyz")),
            "quat": comp.struct("orientation", quat, tuple("xyzw")),
        }
    kind = spec.get("kind", "per_range")
    if kind not in KINDS:
        raise DataFormatError(where, f"{use}: kind must be one of {KINDS}, got {kind!r}")
    for k in ("range", "anchor_id"):
        if k not in spec:
            raise DataFormatError(where, f"{use} (topic {comp.topic!r}): key {k!r} is required")
    if "tag_id" in spec and "tag" in spec:
        raise DataFormatError(where, f"{use}: give 'tag_id' (a field) or 'tag' (a constant)")
    out = {
        "range": comp.number("range", spec["range"]),
        "anchor": comp.ident("anchor_id", spec["anchor_id"]),
    }
    if "anchor_position" in spec:
        out["pos"] = comp.xyz("anchor_position", spec["anchor_position"])
    if "tag_id" in spec:
        tag_comp = _Compiler(comp.f, comp.typename, comp.topic, array=False)
        out["tag"] = tag_comp.ident("tag_id", spec["tag_id"])
    return out


def _pass(bag: Path, reader, conns: list, topics: dict[str, _Topic]) -> None:
    """One pass over the bag's messages of ``conns``, keeping each topic's raw messages."""
    handlers = {t.topic: (t.buf.extend, t.sizes.append, t.bag_t.append) for t in topics.values()}
    topic = None
    try:
        for conn, t, raw in reader.messages(connections=conns):
            topic = conn.topic
            extend, add_size, add_t = handlers[topic]
            extend(raw)
            add_size(len(raw))
            add_t(t)
    except Exception as e:
        raise DataFormatError(
            bag, f"topic {topic!r}: cannot read the bag: {type(e).__name__}: {e}"
        ) from None
    for t in topics.values():
        if not t.sizes:
            raise DataFormatError(bag, f"topic {t.topic!r} has no messages")


def _times(t: _Topic, cols: dict, warnings: list[str]) -> np.ndarray:
    if "stamp" not in cols:
        return cols["bag_ns"]
    ns = cols["stamp"]
    if t.stamp_mode == "auto" and not ns.any():
        warnings.append(f"topic {t.topic!r}: every header stamp is 0; used the bag's receive times")
        return cols["bag_ns"]
    return ns


def _assemble(bag, topics, used, gt_file, store, cdr: bool) -> _Data:
    warnings: list[str] = []
    parts: list[tuple] = []
    imu = gt = None
    for topic, uses in used.items():
        t = topics[topic]
        try:
            cols = t.columns(store, cdr)
        except DataFormatError:
            raise
        except Exception as e:
            raise DataFormatError(
                bag, f"topic {topic!r}: cannot read a message: {type(e).__name__}: {e}"
            ) from None
        ns = _times(t, cols, warnings)
        for use, spec in uses:
            if use.startswith("ranges"):
                parts.append(_ranges_of(bag, topic, spec, use, cols, ns))
            elif use == "imu":
                x = np.column_stack([cols["imu.acc"], cols["imu.gyro"]])
                imu = _clean_series(bag, ns, x, f"IMU (topic {topic!r})", warnings)
            else:
                x = np.column_stack([cols["gt.pos"], cols["gt.quat"]])
                gt = _clean_series(bag, ns, x, f"ground truth (topic {topic!r})", warnings)
    if gt_file is not None:
        ns, poses = _read_tum(gt_file)
        gt = _clean_series(gt_file, ns, poses, "ground truth", warnings)
    pos = None
    if any(p[4] is not None for p in parts):
        pos = np.concatenate(
            [p[4] if p[4] is not None else np.full((len(p[0]), 3), np.nan) for p in parts]
        )
    return _Data(
        r_ns=np.concatenate([p[0] for p in parts]),
        r_tag=np.concatenate([p[1] for p in parts]),
        r_anchor=np.concatenate([p[2] for p in parts]),
        r_range=np.concatenate([p[3] for p in parts]),
        r_pos=pos,
        imu_ns=None if imu is None else imu[0],
        imu=None if imu is None else imu[1],
        gt_ns=None if gt is None else gt[0],
        gt=None if gt is None else gt[1],
        warnings=warnings,
    )


def _same_lengths(bag, topic, spec, lens, other, what: str, key: str) -> None:
    """A `DataFormatError` naming the first message whose ``key`` array is not as long as its
    ranges."""
    bad = other != lens
    if bad.any():
        k = int(np.argmax(bad))
        raise DataFormatError(
            bag,
            f"topic {topic!r}: message {k + 1} has {lens[k]} ranges in {spec['range']!r} "
            f"but {other[k]} {what} in {spec[key]!r}",
        )


def _ranges_of(bag, topic, spec, use, cols, ns):
    """(ns, tag ids, anchor ids, ranges, positions or None) of one range source."""
    scale = float(spec.get("range_scale", 1.0))
    r = cols[f"{use}.range"]
    anchor = cols[f"{use}.anchor"]
    pos = cols.get(f"{use}.pos")
    tag = cols.get(f"{use}.tag")
    if spec.get("kind", "per_range") != "array":
        if tag is None:
            tag = np.full(len(ns), _ids(np.array([spec.get("tag", "0")], dtype=object))[0])
        return ns, tag, anchor, r * scale, pos
    lens, r = r
    if isinstance(anchor, _Fixed):
        bad = lens != len(anchor)
        if bad.any():
            k = int(np.argmax(bad))
            raise DataFormatError(
                bag,
                f"topic {topic!r}: message {k + 1} has {lens[k]} ranges in {spec['range']!r} "
                f"but the mapping lists {len(anchor)} anchor ids",
            )
        anchor = np.tile(np.array(anchor, dtype=object), len(lens))
    else:
        alens, anchor = anchor
        _same_lengths(bag, topic, spec, lens, alens, "anchor ids", "anchor_id")
    if pos is not None:
        plens, pos = pos
        _same_lengths(bag, topic, spec, lens, plens, "anchor positions", "anchor_position")
    if tag is None:
        tag = np.full(len(r), _ids(np.array([spec.get("tag", "0")], dtype=object))[0])
    else:
        tag = np.repeat(tag, lens)
    return np.repeat(ns, lens), tag, anchor, r * scale, pos


def _concat(col, n: int) -> np.ndarray:
    """The per-message lists or arrays of ``col`` one after another (``n`` entries)."""
    arrs = [np.asarray(x) for x in col if len(x)]
    if not arrs:
        return np.zeros(0)
    out = np.concatenate(arrs)
    assert len(out) == n
    return out


def _ids(values) -> np.ndarray:
    """Ids as stripped strings (integral numbers without a decimal point)."""
    codes, uniq = pd.factorize(np.asarray(values, dtype=object).reshape(-1))
    names = []
    for u in uniq:
        if isinstance(u, (bytes, np.bytes_)):
            u = u.decode(errors="replace")
        if isinstance(u, (float, np.floating)) and float(u).is_integer():
            u = int(u)
        names.append(str(u).strip())
    return np.array(names + [""], dtype=object)[codes]


def _clean_series(where, ns: np.ndarray, x: np.ndarray, what: str, warnings: list[str]):
    """Sorted by time, without non-finite samples and repeated times (each counted)."""
    ns = np.asarray(ns, dtype=np.int64)
    x = np.asarray(x, dtype=np.float64)
    if len(ns) and (np.diff(ns) < 0).any():
        warnings.append(f"{what}: samples out of time order; sorted")
        order = np.argsort(ns, kind="stable")
        ns, x = ns[order], x[order]
    bad = ~np.isfinite(x).all(axis=1)
    if x.shape[1] == 7:  # poses: unit quaternions
        norm = np.linalg.norm(np.where(bad[:, None], 0.0, x[:, 3:]), axis=1)
        zero = ~bad & (norm < 1e-9)
        if zero.any():
            warnings.append(f"{what}: dropped {int(zero.sum())} pose(s) with a zero quaternion")
        fix = ~bad & ~zero & (np.abs(norm - 1.0) > 1e-12)
        x[fix, 3:] /= norm[fix, None]
        bad |= zero
    if bad.any():
        warnings.append(f"{what}: dropped {int(bad.sum())} sample(s) with non-finite values")
    keep = ~bad
    kept = np.flatnonzero(keep)
    rep = np.zeros(len(ns), dtype=bool)
    rep[kept[1:]] = ns[kept[1:]] == ns[kept[:-1]]
    if rep.any():
        warnings.append(f"{what}: dropped {int(rep.sum())} sample(s) repeating a time")
    keep &= ~rep
    if not keep.any():
        raise DataFormatError(where, f"{what}: no valid sample")
    return ns[keep], x[keep]


def _seconds_ns(s: str) -> int:
    return int((Decimal(s) * NS).to_integral_value())


def _read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A TUM trajectory (``t x y z qx qy qz qw`` per line): times in ns, and the poses."""
    ns, poses = [], []
    for i, line in enumerate(path.read_text().splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        p = s.replace(",", " ").split()
        if len(p) != 8:
            raise DataFormatError(
                path, f"expected 8 values (t x y z qx qy qz qw), got {len(p)}", line=i
            )
        try:
            ns.append(_seconds_ns(p[0]))
            poses.append([float(v) for v in p[1:]])
        except (InvalidOperation, ValueError):
            raise DataFormatError(path, f"non-numeric value in {s!r}", line=i) from None
    if not ns:
        raise DataFormatError(path, "no poses in the TUM file")
    return np.array(ns, dtype=np.int64), np.array(poses, dtype=np.float64)


def _resolve_path(p, base: Path | None) -> Path:
    p = Path(str(p)).expanduser()
    return p if p.is_absolute() or base is None else base / p


# ------------------------------------------------------------------------ sequences
def _points(where, spec, base, what: str) -> dict[str, np.ndarray]:
    """Points from an inline dict, a YAML file (id: [x, y, z]) or a CSV (anchor_id,x,y,z)."""
    if isinstance(spec, (str, Path)):
        path = _resolve_path(spec, base)
        if not path.is_file():
            raise DataFormatError(path, f"{what} file not found")
        if path.name.lower().endswith((".csv", ".csv.gz")):
            id_col = "tag_id" if what == "tags" else "anchor_id"
            ids, xyz = _read_points(path, id_col, [id_col, "x", "y", "z"])
            return dict(zip(ids, xyz, strict=True))
        try:
            spec = yaml.safe_load(path.read_text())
        except yaml.YAMLError as e:
            raise DataFormatError(path, f"invalid YAML: {e}") from None
        where = path
    if not isinstance(spec, dict) or not spec:
        raise DataFormatError(where, f"{what}: expected id -> [x, y, z], got {spec!r}")
    out = {}
    for k, v in spec.items():
        try:
            xyz = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            xyz = None
        if xyz is None or xyz.shape != (3,) or not np.isfinite(xyz).all():
            raise DataFormatError(where, f"{what} {k!r}: expected [x, y, z], got {v!r}")
        out[_ids([k])[0]] = xyz
    return out


def _natural(ids) -> list[str]:
    """Ids sorted as numbers where they are numbers."""

    def key(s: str):
        try:
            return (0, int(s), "")
        except ValueError:
            return (1, 0, s)

    return sorted(ids, key=key)


def _meta(where, mapping: dict) -> Meta:
    d = mapping.get("meta") or {}
    if not isinstance(d, dict):
        raise DataFormatError(where, f"meta: expected a mapping, got {d!r}")
    if "planar" in d and not isinstance(d["planar"], bool):
        raise DataFormatError(where, f"meta: 'planar' must be true or false, got {d['planar']!r}")
    if d.get("planar") and not isinstance(d.get("height"), (int, float)):
        raise DataFormatError(where, "meta: 'height' (a number, metres) is required when planar")
    try:
        return Meta.from_dict(d)
    except ValueError as e:
        raise DataFormatError(where, f"meta: {e}") from None


def _anchors(bag, data: _Data, mapping: dict, base, where) -> dict[str, np.ndarray]:
    spec = mapping.get("anchors", ANCHORS_FROM_MESSAGES)
    if spec not in (None, ANCHORS_FROM_MESSAGES):
        anchors = _points(where, spec, base, "anchors")
        missing = sorted(set(data.r_anchor) - set(anchors))
        if missing:
            raise DataFormatError(
                bag,
                f"anchor id(s) {_natural(missing)[:20]} of the ranges have no position in the "
                f"given anchors (ids {list(anchors)[:20]})",
            )
        return anchors
    anchors = {}
    if data.r_pos is not None:
        codes, uniq = pd.factorize(data.r_anchor)
        for j, a in enumerate(uniq):
            p = data.r_pos[codes == j]
            p = p[np.isfinite(p).all(axis=1)]
            if len(p):
                anchors[a] = np.median(p, axis=0)
    missing = sorted(set(data.r_anchor) - set(anchors))
    if missing:
        raise DataFormatError(
            bag,
            f"anchor id(s) {_natural(missing)[:20]} have no position: the range messages report "
            "none (no 'anchor_position' in the mapping's range source, or no finite value); "
            "give 'anchors' in the mapping (a YAML or CSV file, or an inline dict) or --anchors",
        )
    return {a: anchors[a] for a in _natural(anchors)}


def _tags(data: _Data, mapping: dict, base, where) -> dict[str, np.ndarray]:
    seen = _natural(set(data.r_tag))
    if mapping.get("tags") is None:
        if len(seen) > 1:
            raise DataFormatError(
                where,
                f"the ranges come from tags {seen}: give their lever arms under 'tags' "
                "(tag id -> [x, y, z] in the body frame)",
            )
        return {seen[0]: np.zeros(3)}
    tags = _points(where, mapping["tags"], base, "tags")
    missing = sorted(set(seen) - set(tags))
    if missing:
        raise DataFormatError(
            where, f"tag id(s) {missing} of the ranges are not under 'tags' ({list(tags)})"
        )
    return tags


def _build(bag: Path, data: _Data, mapping: dict, base, where, name) -> tuple[Sequence, DataReport]:
    meta = _meta(where, mapping)
    report = DataReport(source=str(bag))
    report.warnings += data.warnings
    if len(data.r_ns) == 0:
        srcs = mapping["ranges"]
        topics = [s.get("topic") for s in ([srcs] if isinstance(srcs, dict) else srcs)]
        raise DataFormatError(bag, f"the messages of {topics} hold no range")
    anchors = _anchors(bag, data, mapping, base, where)
    tags = _tags(data, mapping, base, where)
    anchor_ids, tag_ids = list(anchors), list(tags)
    M, A = len(tag_ids), len(anchor_ids)

    relative = mapping.get("time", "relative") == "relative"
    starts = [int(data.r_ns.min())] + [
        int(x[0]) for x in (data.imu_ns, data.gt_ns) if x is not None
    ]
    origin = min(starts) if relative else 0

    # Ranges in time order (stable: bag order within a time); drop invalid ones and repeated
    # measurements. Ranges outside the ground truth's span stay (not scored, not trained on).
    order = np.argsort(data.r_ns, kind="stable")
    ns = data.r_ns[order]
    r = data.r_range[order]
    flat = _index(data.r_tag[order], tag_ids) * A + _index(data.r_anchor[order], anchor_ids)
    report.range_rows = len(r)
    keep = np.ones(len(r), dtype=bool)
    for bad, what in invalid_ranges(r, "no measurement"):
        report.drop(what, bad, line_offset=1)
        keep &= ~bad
    rows = np.flatnonzero(keep)
    o = np.lexsort((rows, flat[rows], ns[rows]))  # by time, then tag x anchor, then bag order
    same = (ns[rows][o[1:]] == ns[rows][o[:-1]]) & (flat[rows][o[1:]] == flat[rows][o[:-1]])
    dup = np.zeros(len(r), dtype=bool)
    dup[rows[o[1:][same]]] = True
    report.drop("duplicated measurement (kept the first)", dup, line_offset=1)
    keep &= ~dup
    if not keep.any():
        raise DataFormatError(
            bag, f"no valid range left: all {len(r)} ranges dropped ({report.dropped})"
        )
    steps_ns, k = np.unique(ns[keep], return_inverse=True)
    ranges = np.zeros((len(steps_ns), M, A))
    mask = np.zeros((len(steps_ns), M, A), dtype=bool)
    idx = k * (M * A) + flat[keep]
    ranges.reshape(-1)[idx] = r[keep]
    mask.reshape(-1)[idx] = True
    report.steps, report.measurements = len(steps_ns), int(keep.sum())

    def sec(x: np.ndarray) -> np.ndarray:
        return (x - origin) / NS

    t = sec(steps_ns)
    kw = {}
    if data.imu is not None:
        kw["imu_t"], kw["imu"] = sec(data.imu_ns), data.imu
        report.check_imu(kw["imu_t"], t)
    if data.gt is not None:
        kw["gt_t"], kw["gt"] = sec(data.gt_ns), data.gt
        report.gt_samples = len(data.gt)
    meta.extra.setdefault("source", f"ROS bag {bag.name}")
    if relative:
        meta.extra.setdefault("time_origin_ns", origin)
    seq = Sequence(
        name or _stem(bag),
        anchor_ids,
        np.array([anchors[a] for a in anchor_ids]),
        tag_ids,
        np.array([tags[i] for i in tag_ids]),
        t,
        ranges,
        mask,
        meta=meta,
        **kw,
    )
    report.check_anchors(seq.anchors_w, planar=meta.planar, body_side=meta.body_side)
    return seq, report


def _index(ids: np.ndarray, names: list[str]) -> np.ndarray:
    codes, uniq = pd.factorize(ids)
    lut = {a: i for i, a in enumerate(names)}
    return np.array([lut[u] for u in uniq], dtype=np.int64)[codes]


def _stem(bag: Path) -> str:
    return bag.name if bag.is_dir() else bag.stem


def _load(bag: Path, mapping: dict, path: Path | None, name) -> tuple[Sequence, DataReport]:
    where = "<mapping>" if path is None else path
    base = None if path is None else path.parent
    _check_keys(where, mapping, TOP_KEYS, "mapping")
    if mapping.get("time", "relative") not in TIME_MODES:
        raise DataFormatError(where, f"time must be one of {TIME_MODES}, got {mapping['time']!r}")
    _meta(where, mapping)  # a bad meta is a mapping error, found before reading the bag
    data = _read_bag(bag, mapping, base, where)
    return _build(bag, data, mapping, base, where, name)


def load_bag_report(
    bag: str | Path, mapping: str | Path | dict, name: str | None = None
) -> tuple[Sequence, DataReport]:
    """`load_bag` without logging: the sequence and its `DataReport`."""
    d, path = load_mapping(mapping)
    return _load(Path(bag), d, path, name)


def load_bag(bag: str | Path, mapping: str | Path | dict, name: str | None = None) -> Sequence:
    """One bag as a `Sequence` (named after the bag unless ``name``); logs its `DataReport`.

    Args:
        bag: a ROS 1 ``.bag`` file, or a ROS 2 bag folder, ``.db3`` or ``.mcap`` file.
        mapping: a shipped mapping's name, a mapping YAML file or a mapping dict.

    Raises:
        DataFormatError: naming the bag or the mapping, the topic and the field at fault.
    """
    seq, report = load_bag_report(bag, mapping, name=name)
    report.log()
    return seq


def import_dataset(
    src: str | Path,
    dst: str | Path,
    compress: bool = True,
    mapping: str | Path | dict | None = None,
    anchors: str | Path | None = None,
    groundtruth: str | Path | None = None,
    imu: str | None = None,
) -> list[Path]:
    """Convert the bag ``src`` into the sequence directory ``dst/<bag stem>/``.

    Args:
        compress: write gzipped CSVs.
        mapping: a shipped mapping's name, a mapping YAML file or a mapping dict.
        anchors: an anchors file (YAML ``id: [x, y, z]`` or CSV ``anchor_id,x,y,z``) in place
            of the mapping's ``anchors``.
        groundtruth: a TUM file, or a topic of the bag, in place of the mapping's
            ``groundtruth``.
        imu: a ``sensor_msgs/Imu`` topic in place of the mapping's ``imu``.
    """
    src = Path(src)
    if mapping is None:
        raise DataFormatError(src, f"a mapping is required (shipped: {shipped_mappings()})")
    d, path = load_mapping(mapping)
    if anchors is not None:
        d["anchors"] = str(Path(anchors).resolve())
    if groundtruth is not None:
        g = Path(groundtruth)
        d["groundtruth"] = {"file": str(g.resolve())} if g.is_file() else {"topic": str(g)}
    if imu is not None:
        d["imu"] = imu
    seq, report = _load(src, d, path, None)
    report.log()
    return [write_sequence(seq, Path(dst) / _stem(src), compress=compress)]
