"""Encoding of `wire.messages` to bytes and back: the same bytes on ZeroMQ and in MCAP.

Every topic except "view" is CBOR (RFC 8949, MCAP message encoding "cbor"): one
map per message, arrays as RFC 8746 row-major multi-dimensional arrays (tag 40)
around little-endian typed arrays (tags 64, 70, 79, 86). The view topic is JSON
with a JSON Schema so that Foxglove can plot it. docs/messages.md is the full
specification; this module is its reference implementation.

Decoding never raises anything but `DecodeError` (a ValueError), so a caller can
count bad messages without guarding against arbitrary exception types.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
from collections.abc import Callable, Iterator
from typing import Any, Final

import cbor2
import numpy as np

from wire import messages as m
from wire.messages import (
    SCHEMA_VERSION,
    TOPIC_DECODED,
    TOPIC_FORCES,
    TOPIC_GAP,
    TOPIC_IMU,
    TOPIC_STATUS,
    TOPIC_VIEW,
    DecodedBlock,
    ForceBlock,
    Gap,
    Header,
    ImuBlock,
    Message,
    Status,
    ViewSample,
)

ENCODING: Final = "cbor"  # MCAP message_encoding of every topic but "view"
VIEW_ENCODING: Final = "json"  # MCAP message_encoding of the "view" topic
VIEW_MAX_RATE_HZ: Final = 200.0

TOPICS: Final[list[str]] = [
    TOPIC_FORCES, TOPIC_IMU, TOPIC_DECODED, TOPIC_STATUS, TOPIC_GAP, TOPIC_VIEW,
]


class DecodeError(ValueError):
    """A payload that is not a valid message of the expected topic and schema version."""


class EncodeError(ValueError):
    """A message whose contents do not fit the schema (wrong shape, dtype, type)."""


# --- array fields -------------------------------------------------------------

# RFC 8746 typed-array tags for the dtypes used (all little-endian). bool travels
# as uint8 0/1 (tag 64) because RFC 8746 has no boolean typed array.
TAG_NDARRAY: Final = 40  # row-major multi-dimensional array: [dims, typed array]
_TAGS: Final[dict[str, int]] = {"bool": 64, "<u4": 70, "<i8": 79, "<f8": 86}
_DTYPES: Final[dict[str, np.dtype[Any]]] = {
    "bool": np.dtype(np.bool_), "<u4": np.dtype("<u4"), "<i8": np.dtype("<i8"),
    "<f8": np.dtype("<f8"),
}
_DTYPE_NAMES: Final[dict[int, str]] = {
    64: "uint8", 65: "uint16 BE", 66: "uint32 BE", 67: "uint64 BE", 68: "uint8 clamped",
    69: "uint16 LE", 70: "uint32 LE", 71: "uint64 LE", 72: "int8", 73: "int16 BE",
    74: "int32 BE", 75: "int64 BE", 77: "int16 LE", 78: "int32 LE", 79: "int64 LE",
    80: "float16 BE", 81: "float32 BE", 82: "float64 BE", 83: "float128 BE",
    84: "float16 LE", 85: "float32 LE", 86: "float64 LE", 87: "float128 LE",
}

N: Final = -1  # shape placeholder: the block's sample count, equal across a message


@dataclasses.dataclass(frozen=True)
class ArraySpec:
    dtype: str  # key of _DTYPES
    shape: tuple[int, ...]  # N for the per-block sample count
    # None: required. Otherwise an optional field added after version 1 (the version
    # rule): a message may leave it out (the dataclass holds None), and a reader fills
    # it with this value. Optional fields come after the required ones.
    default: float | None = None


ARRAYS: Final[dict[str, dict[str, ArraySpec]]] = {
    TOPIC_FORCES: {
        "volts": ArraySpec("<f8", (N, 12)),
        "scale_n_per_v": ArraySpec("<f8", (12,)),
        "offset_v": ArraySpec("<f8", (12,)),
        "saturated": ArraySpec("bool", (N, 12)),
    },
    TOPIC_IMU: {
        "host_ns": ArraySpec("<i8", (N,)),
        "device_ns": ArraySpec("<i8", (N,)),
        "acc": ArraySpec("<f8", (N, 3)),
        "gyro": ArraySpec("<f8", (N, 3)),
        "quat": ArraySpec("<f8", (N, 4)),
        "temperature_c": ArraySpec("<f8", (N,)),
        "sample_mono_ns": ArraySpec("<i8", (N,), default=-1),
        "read_mono_ns": ArraySpec("<i8", (N,), default=-1),
        "mag": ArraySpec("<f8", (N, 3), default=math.nan),
        "pressure_pa": ArraySpec("<f8", (N,), default=math.nan),
    },
    TOPIC_DECODED: {
        "acc": ArraySpec("<f8", (N, 3)),
        "eps": ArraySpec("<f8", (N, 3)),
        "quat": ArraySpec("<f8", (N, 4)),
        "body_rate": ArraySpec("<f8", (N, 3)),
        "residuals": ArraySpec("<f8", (N, 6)),
        "flags": ArraySpec("<u4", (N,)),
        "specific_force": ArraySpec("<f8", (N, 3), default=math.nan),
        "eps_body": ArraySpec("<f8", (N, 3), default=math.nan),
        "attitude_sigma": ArraySpec("<f8", (N, 2), default=math.nan),
    },
}

# Optional scalar fields and the value a reader fills when a message lacks them.
DECODED_ATTITUDE_DEFAULT: Final = "integrate"
PUBLISH_MONO_NS_DEFAULT: Final = -1  # header.publish_mono_ns: not published (yet)

_CLASSES: Final[dict[str, type]] = {
    TOPIC_FORCES: ForceBlock, TOPIC_IMU: ImuBlock, TOPIC_DECODED: DecodedBlock,
    TOPIC_STATUS: Status, TOPIC_GAP: Gap, TOPIC_VIEW: ViewSample,
}
_SCHEMA_NAMES: Final[dict[str, str]] = {
    topic: f"sixaxis.{cls.__name__}" for topic, cls in _CLASSES.items()
}

_I64_MIN: Final = -(2**63)
_I64_MAX: Final = 2**63 - 1


def _fmt_shape(shape: tuple[int, ...]) -> str:
    return "(" + ", ".join("N" if d == N else str(d) for d in shape) + ")"


def _encode_array(name: str, value: Any, spec: ArraySpec, n: int | None) -> tuple[Any, int]:
    """Array field -> CBOR tag 40 item; returns (item, block sample count)."""
    a = np.asarray(value)
    target = _DTYPES[spec.dtype]
    kind = a.dtype.kind
    if a.dtype != target:  # usually equal: then nothing to check or convert
        if spec.dtype == "bool":
            ok = kind == "b"
        elif spec.dtype == "<f8":
            ok = kind in "fiub"
        else:  # integer targets: integers whose values fit
            ok = kind in "iub"
            if ok and a.size and kind != "b":
                info = np.iinfo(target)
                ok = int(a.min()) >= info.min and int(a.max()) <= info.max
        if not ok:
            raise EncodeError(f"field {name!r}: dtype {a.dtype} does not convert to {target}")
        a = a.astype(target)
    if a.ndim != len(spec.shape):
        raise EncodeError(f"field {name!r}: shape {a.shape}, expected {_fmt_shape(spec.shape)}")
    for got, want in zip(a.shape, spec.shape, strict=True):
        if want == N:
            if n is None:
                n = got
            elif got != n:
                raise EncodeError(f"field {name!r}: {got} samples, other fields have {n}")
        elif got != want:
            raise EncodeError(
                f"field {name!r}: shape {a.shape}, expected {_fmt_shape(spec.shape)}")
    # tobytes() writes C (row-major) order whatever the memory layout of `a`.
    item = cbor2.CBORTag(TAG_NDARRAY, [list(a.shape), cbor2.CBORTag(_TAGS[spec.dtype],
                                                                    a.tobytes())])
    return item, (n if n is not None else -1)


def _decode_array(name: str, item: Any, spec: ArraySpec, n: int | None) -> tuple[Any, int]:
    if not isinstance(item, cbor2.CBORTag) or item.tag != TAG_NDARRAY:
        raise DecodeError(f"field {name!r}: expected an RFC 8746 array (tag 40)")
    body = item.value
    if type(body) not in (list, tuple) or len(body) != 2:
        raise DecodeError(f"field {name!r}: tag 40 must hold [dims, typed array]")
    dims, typed = body
    if type(dims) not in (list, tuple):
        raise DecodeError(f"field {name!r}: dims must be a list of non-negative integers")
    for d in dims:
        if type(d) is not int or not 0 <= d <= _I64_MAX:
            raise DecodeError(f"field {name!r}: dims must be a list of non-negative integers")
    shape = tuple(dims)
    if len(shape) != len(spec.shape):
        raise DecodeError(
            f"field {name!r}: shape {shape}, expected {_fmt_shape(spec.shape)}")
    for got, want in zip(shape, spec.shape, strict=True):
        if want == N:
            if n is None:
                n = got
            elif got != n:
                raise DecodeError(f"field {name!r}: {got} samples, other fields have {n}")
        elif got != want:
            raise DecodeError(
                f"field {name!r}: shape {shape}, expected {_fmt_shape(spec.shape)}")
    want_tag = _TAGS[spec.dtype]
    if not isinstance(typed, cbor2.CBORTag) or not isinstance(typed.value, bytes):
        raise DecodeError(f"field {name!r}: expected a typed array (tag {want_tag})")
    if typed.tag != want_tag:
        got_name = _DTYPE_NAMES.get(typed.tag, f"tag {typed.tag}")
        raise DecodeError(f"field {name!r}: dtype {got_name} (tag {typed.tag}), expected "
                          f"{_DTYPE_NAMES[want_tag]} (tag {want_tag})")
    dtype = _DTYPES[spec.dtype]
    count = math.prod(shape)
    if len(typed.value) != count * dtype.itemsize:
        raise DecodeError(f"field {name!r}: {len(typed.value)} bytes for shape {shape} "
                          f"of {dtype.itemsize}-byte items")
    if spec.dtype == "bool":
        raw = np.frombuffer(typed.value, dtype=np.uint8)
        if raw.size and int(raw.max()) > 1:
            raise DecodeError(f"field {name!r}: boolean array holds a value other than 0/1")
        arr = raw.astype(np.bool_)
    else:
        # Copy: the array must be writable and must not pin the payload buffer.
        arr = np.frombuffer(typed.value, dtype=dtype).copy()
    return arr.reshape(shape), (n if n is not None else -1)


# --- scalar checks ------------------------------------------------------------


def _int(name: str, v: Any) -> int:
    if type(v) is not int or not _I64_MIN <= v <= _I64_MAX:
        raise DecodeError(f"field {name!r}: expected a 64-bit integer, got {type(v).__name__}")
    return v


def _float(name: str, v: Any) -> float:
    # A CBOR float of any width (cbor2 gives float), never an integer: the document
    # specifies the type, and a reader in another language may not convert.
    if type(v) is not float:
        raise DecodeError(f"field {name!r}: expected a number, got {type(v).__name__}")
    return v


def _str(name: str, v: Any) -> str:
    if type(v) is not str:
        raise DecodeError(f"field {name!r}: expected a text string, got {type(v).__name__}")
    return v


def _get(d: dict[Any, Any], key: str, where: str) -> Any:
    try:
        return d[key]
    except KeyError:
        raise DecodeError(f"{where}: missing field {key!r}") from None


# --- header -------------------------------------------------------------------


def _check_int_out(name: str, v: Any) -> int:
    # Producers compute counters with numpy: accept numpy integers, send plain ints.
    if isinstance(v, bool) or not isinstance(v, int | np.integer):
        raise EncodeError(f"field {name!r}: expected an integer, got {type(v).__name__}")
    iv = int(v)
    if not _I64_MIN <= iv <= _I64_MAX:
        raise EncodeError(f"field {name!r}: {iv} does not fit in 64 bits")
    return iv


def _check_float_out(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating):
        raise EncodeError(f"field {name!r}: expected a number, got {type(v).__name__}")
    return float(v)


def _check_str_out(name: str, v: Any) -> str:
    if not isinstance(v, str):
        raise EncodeError(f"field {name!r}: expected str, got {type(v).__name__}")
    return v


def _header_out(h: Header) -> dict[str, Any]:
    if not isinstance(h, Header):
        raise EncodeError(f"header: expected wire.messages.Header, got {type(h).__name__}")
    if h.schema_version != SCHEMA_VERSION:
        raise EncodeError(f"header: schema_version {h.schema_version}, this codec writes "
                          f"version {SCHEMA_VERSION}")
    out = {
        "seq": _check_int_out("seq", h.seq),
        "first_sample": _check_int_out("first_sample", h.first_sample),
        "rate_hz": _check_float_out("rate_hz", h.rate_hz),
        "utc_ns": _check_int_out("utc_ns", h.utc_ns),
        "mono_ns": _check_int_out("mono_ns", h.mono_ns),
        "source": _check_str_out("source", h.source),
        "schema_version": SCHEMA_VERSION,
    }
    # Optional, written only when set: a message that never went through a Publisher
    # (and the documented byte-exact example) stays as before.
    publish = _check_int_out("publish_mono_ns", h.publish_mono_ns)
    if publish != PUBLISH_MONO_NS_DEFAULT:
        out["publish_mono_ns"] = publish
    return out


def _schema_version(d: Any) -> None:
    """Check the version first, so a newer message is reported as such, not as malformed."""
    if not isinstance(d, dict):
        raise DecodeError(f"header: expected a map, got {type(d).__name__}")
    v = _get(d, "schema_version", "header")
    if type(v) is not int:
        raise DecodeError("header: schema_version is not an integer")
    if v != SCHEMA_VERSION:
        raise DecodeError(f"schema version {v}, this decoder reads version {SCHEMA_VERSION}")


def _header_in(d: Any) -> Header:
    _schema_version(d)
    return Header(
        seq=_int("header.seq", _get(d, "seq", "header")),
        first_sample=_int("header.first_sample", _get(d, "first_sample", "header")),
        rate_hz=_float("header.rate_hz", _get(d, "rate_hz", "header")),
        utc_ns=_int("header.utc_ns", _get(d, "utc_ns", "header")),
        mono_ns=_int("header.mono_ns", _get(d, "mono_ns", "header")),
        source=_str("header.source", _get(d, "source", "header")),
        schema_version=SCHEMA_VERSION,
        publish_mono_ns=(_int("header.publish_mono_ns", d["publish_mono_ns"])
                         if "publish_mono_ns" in d else PUBLISH_MONO_NS_DEFAULT),
    )


def _units_in(topic: str, d: Any, doc: dict[Any, Any]) -> None:
    if not isinstance(d, dict):
        raise DecodeError("units: expected a map")
    arrays = ARRAYS.get(topic, {})
    for key, unit in m.UNITS[topic].items():
        spec = arrays.get(key)
        if spec is not None and spec.default is not None and key not in doc:
            continue  # an optional field the message does not carry
        got = d.get(key)
        if got != unit:
            raise DecodeError(f"units: field {key!r} in {got!r}, this decoder expects {unit!r}")


# --- CBOR messages ------------------------------------------------------------


def _fields_out(topic: str, msg: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    n: int | None = None
    for name, spec in ARRAYS.get(topic, {}).items():
        value = getattr(msg, name)
        if value is None and spec.default is not None:
            continue  # optional field not sent
        out[name], n = _encode_array(name, value, spec, n)
    if topic == TOPIC_DECODED:
        out["method"] = _check_str_out("method", msg.method)
        out["attitude"] = _check_str_out("attitude", msg.attitude)
    elif topic == TOPIC_STATUS:
        for key in ("level", "component", "text"):
            out[key] = _check_str_out(key, getattr(msg, key))
        if not isinstance(msg.counters, dict):
            raise EncodeError("field 'counters': expected dict[str, int]")
        out["counters"] = {_check_str_out("counters key", k): _check_int_out(f"counters[{k}]", v)
                           for k, v in msg.counters.items()}
        ok = list(msg.channel_ok)
        if not all(isinstance(b, bool | np.bool_) for b in ok):
            raise EncodeError("field 'channel_ok': expected a list of bool")
        out["channel_ok"] = [bool(b) for b in ok]
    elif topic == TOPIC_GAP:
        out["stream"] = _check_str_out("stream", msg.stream)
        out["lost"] = _check_int_out("lost", msg.lost)
        out["reason"] = _check_str_out("reason", msg.reason)
    return out


def _fields_in(topic: str, d: dict[Any, Any]) -> dict[str, Any]:
    kw: dict[str, Any] = {}
    n: int | None = None
    for name, spec in ARRAYS.get(topic, {}).items():
        if spec.default is not None and name not in d:
            # The documented default; n is known from the required fields before it.
            shape = tuple(max(n or 0, 0) if s == N else s for s in spec.shape)
            kw[name] = np.full(shape, spec.default, dtype=_DTYPES[spec.dtype])
            continue
        kw[name], n = _decode_array(name, _get(d, name, topic), spec, n)
    if topic == TOPIC_DECODED:
        kw["method"] = _str("method", _get(d, "method", topic))
        kw["attitude"] = _str("attitude", d.get("attitude", DECODED_ATTITUDE_DEFAULT))
    elif topic == TOPIC_STATUS:
        for key in ("level", "component", "text"):
            kw[key] = _str(key, _get(d, key, topic))
        counters = _get(d, "counters", topic)
        if not isinstance(counters, dict):
            raise DecodeError("field 'counters': expected a map")
        kw["counters"] = {_str("counters key", k): _int(f"counters[{k!r}]", v)
                          for k, v in counters.items()}
        ok = _get(d, "channel_ok", topic)
        if not isinstance(ok, list | tuple) or not all(type(b) is bool for b in ok):
            raise DecodeError("field 'channel_ok': expected an array of booleans")
        kw["channel_ok"] = list(ok)
    elif topic == TOPIC_GAP:
        kw["stream"] = _str("stream", _get(d, "stream", topic))
        kw["lost"] = _int("lost", _get(d, "lost", topic))
        kw["reason"] = _str("reason", _get(d, "reason", topic))
    return kw


def peek_seq(data: bytes) -> tuple[int, str] | None:
    """(header.seq, header.source) of a CBOR payload that may not decode as a message
    (e.g. a bad field), or None when even those cannot be read. Never raises."""
    try:
        doc = _loads_cbor(bytes(data))
        h = doc["header"]
        seq, source = h["seq"], h["source"]
    except Exception:  # any garbage: there is simply no seq to account
        return None
    if type(seq) is not int or type(source) is not str:
        return None
    return seq, source


@dataclasses.dataclass(frozen=True)
class Head:
    """A message read as far as its header (`peek`): what a recorder needs of it.

    `samples`: the block's sample count for the block topics (first dimension of its
    first array), 1 for a view sample, 0 for the rest. `message`: the whole message
    for the topics `peek` decodes in full (status, gap, view: small), else None.
    """

    topic: str
    header: Header
    samples: int
    message: Message | None = None


# Topics whose arrays `peek` leaves unread: the large ones, at the sample rate.
PEEK_BLOCK_TOPICS: Final = frozenset((TOPIC_FORCES, TOPIC_IMU, TOPIC_DECODED))
_CBOR_MAP: Final = 5  # major type of a CBOR map
_TAG40_ARRAY2: Final = b"\xd8\x28\x82"  # tag 40 (1-byte form), then an array of 2


def _map_length(fp: io.BytesIO) -> int:
    """The pair count of the definite-length CBOR map at `fp` (DecodeError otherwise)."""
    first = fp.read(1)
    if not first or first[0] >> 5 != _CBOR_MAP:
        raise DecodeError("message must be a CBOR map")
    info = first[0] & 0x1F
    if info < 24:
        return info
    if info > 27:  # 28-30 reserved, 31 indefinite length (never written by this codec)
        raise DecodeError("message must be a definite-length CBOR map")
    width = 1 << (info - 24)
    raw = fp.read(width)
    if len(raw) != width:
        raise DecodeError("not valid CBOR: truncated map header")
    return int.from_bytes(raw, "big")


def _peek_block(topic: str, data: bytes) -> Head:
    """Header and sample count of a block message, without reading its arrays.

    The map is read key by key (this codec writes topic, header, units, then the
    arrays); at the first array only its dims are read, the typed-array bytes are not
    touched. Checked: CBOR map, topic, header (types, schema version), units and the
    first array's tag and rank. Not checked: the arrays themselves (dtype tags, byte
    counts, 0/1 booleans) and trailing bytes: `decode` is the full check.
    """
    fp = io.BytesIO(data)  # shares `data`'s buffer: nothing is copied
    dec = cbor2.CBORDecoder(fp)
    topic_seen = False
    header: Header | None = None
    arrays = ARRAYS[topic]
    try:
        for _ in range(_map_length(fp)):
            key = dec.decode()
            if key in arrays and header is not None:
                spec = arrays[key]
                if fp.read(3) != _TAG40_ARRAY2:
                    raise DecodeError(f"field {key!r}: expected an RFC 8746 array (tag 40)")
                dims = dec.decode()
                if (type(dims) is not list or len(dims) != len(spec.shape)
                        or not all(type(d) is int and d >= 0 for d in dims)):
                    raise DecodeError(f"field {key!r}: dims {dims!r}, expected "
                                      f"{_fmt_shape(spec.shape)}")
                if not topic_seen:
                    raise DecodeError(f"{topic}: missing field 'topic'")
                return Head(topic, header, dims[0])
            value = dec.decode()
            if key == "topic":
                if value != topic:
                    raise DecodeError(f"payload is a {value!r} message, expected {topic!r}")
                topic_seen = True
            elif key == "header":
                header = _header_in(value)
            elif key == "units":
                if not isinstance(value, dict):
                    raise DecodeError("units: expected a map")
                for k, unit in value.items():  # the units of the fields it carries
                    if k in m.UNITS[topic] and unit != m.UNITS[topic][k]:
                        raise DecodeError(f"units: field {k!r} in {unit!r}, this decoder "
                                          f"expects {m.UNITS[topic][k]!r}")
    except DecodeError:
        raise
    except Exception as exc:  # cbor2 raises several types on garbage; fold them into one
        raise DecodeError(f"not valid CBOR: {exc}") from exc
    if not topic_seen:
        raise DecodeError(f"{topic}: missing field 'topic'")
    if header is None:
        raise DecodeError(f"{topic}: missing field 'header'")
    raise DecodeError(f"{topic}: no array field")


def peek(topic: str, data: bytes) -> Head:
    """Payload bytes of `topic` -> its `Head`, reading no more than the header for the
    block topics (raw/forces, raw/imu, decoded); other topics are decoded in full.

    For a recorder, which writes the payload as received: the cost does not grow with
    the block size (`decode` converts every array). Raises only DecodeError, for
    anything `decode` would reject in the part read (see `_peek_block`).
    """
    if topic not in PEEK_BLOCK_TOPICS:
        msg = decode(topic, data)
        return Head(topic, msg.header, 1 if topic == TOPIC_VIEW else 0, msg)
    if not isinstance(data, bytes | bytearray | memoryview):
        raise DecodeError(f"payload must be bytes, got {type(data).__name__}")
    return _peek_block(topic, bytes(data) if not isinstance(data, bytes) else data)


def restamp_publish(topic: str, data: bytes, publish_mono_ns: int) -> bytes:
    """`data` with header.publish_mono_ns set, other keys and values unchanged (their
    order too); `data` itself when it is not a message whose header can be read.

    For payloads sent as they are (Publisher.send_raw): the map is re-encoded with its
    arrays left as opaque tags, so this costs a copy of the bytes, no array conversion.
    """
    try:
        if topic == TOPIC_VIEW:
            d = json.loads(bytes(data).decode("utf-8"))
            d["header"]["publish_mono_ns"] = int(publish_mono_ns)
            return json.dumps(d, separators=(",", ":"), allow_nan=False).encode()
        doc = _loads_cbor(bytes(data))
        doc["header"]["publish_mono_ns"] = int(publish_mono_ns)
        return bytes(cbor2.dumps(doc))
    except Exception:  # not a message (a test's garbage, a foreign topic): sent as is
        return bytes(data)


def topic_of(msg: Message) -> str:
    """The topic a message is published on."""
    topic = getattr(type(msg), "TOPIC", None)
    if topic not in _CLASSES or not isinstance(msg, _CLASSES[topic]):
        raise EncodeError(f"not a wire.messages message: {type(msg).__name__}")
    return str(topic)


def encode(msg: Message) -> bytes:
    """Message -> payload bytes (CBOR; JSON for ViewSample). Raises EncodeError."""
    topic = topic_of(msg)
    if isinstance(msg, ViewSample):
        return encode_view(view_to_dict(msg))
    doc: dict[str, Any] = {
        "topic": topic,
        "header": _header_out(msg.header),
        "units": m.UNITS[topic],
    }
    doc.update(_fields_out(topic, msg))
    return cbor2.dumps(doc)


def _loads_cbor(data: bytes) -> Any:
    fp = io.BytesIO(data)
    try:
        obj = cbor2.CBORDecoder(fp).decode()
    except Exception as exc:  # cbor2 raises several types on garbage; fold them into one
        raise DecodeError(f"not valid CBOR: {exc}") from exc
    if fp.tell() != len(data):
        raise DecodeError(f"{len(data) - fp.tell()} bytes of trailing data after the message")
    return obj


def decode(topic: str, data: bytes) -> Message:
    """Payload bytes of `topic` -> message. Raises only DecodeError."""
    if topic not in _CLASSES:
        raise DecodeError(f"unknown topic {topic!r} (known: {', '.join(TOPICS)})")
    if not isinstance(data, bytes | bytearray | memoryview):
        raise DecodeError(f"payload must be bytes, got {type(data).__name__}")
    data = bytes(data)
    try:
        if topic == TOPIC_VIEW:
            return _view_from_dict(_loads_view(data))
        doc = _loads_cbor(data)
        if not isinstance(doc, dict):
            raise DecodeError(f"message must be a CBOR map, got {type(doc).__name__}")
        got = doc.get("topic")
        if got != topic:
            raise DecodeError(f"payload is a {got!r} message, expected {topic!r}")
        header = _header_in(_get(doc, "header", topic))
        _units_in(topic, _get(doc, "units", topic), doc)
        kw = _fields_in(topic, doc)
        cls: Callable[..., Message] = _CLASSES[topic]
        return cls(header=header, **kw)
    except DecodeError:
        raise
    except Exception as exc:  # defensive: the contract is "DecodeError or a message"
        raise DecodeError(f"malformed {topic!r} message: {type(exc).__name__}: {exc}") from exc


# --- MCAP schemas -------------------------------------------------------------


def encoding_for(topic: str) -> str:
    """MCAP message_encoding of a topic ("cbor", or "json" for the view topic)."""
    if topic not in _CLASSES:
        raise KeyError(f"unknown topic {topic!r}")
    return VIEW_ENCODING if topic == TOPIC_VIEW else ENCODING


def schema_for(topic: str) -> tuple[str, str, bytes]:
    """(schema name, schema encoding, schema data) for an MCAP channel of `topic`.

    CBOR is self-describing: its schema encoding is "" with empty data (MCAP
    registry), and docs/messages.md is the human specification. The view topic
    carries a JSON Schema.
    """
    if topic not in _CLASSES:
        raise KeyError(f"unknown topic {topic!r}")
    name = _SCHEMA_NAMES[topic]
    if topic == TOPIC_VIEW:
        return name, "jsonschema", json.dumps(VIEW_JSON_SCHEMA, indent=1).encode()
    return name, "", b""


# --- the view topic (JSON) ----------------------------------------------------
#
# The JSON Schema sticks to what Foxglove's JSON Schema reader accepts: one "type"
# string per field (no type lists, no oneOf) and "properties" on every object.
# JSON has no NaN, so a NaN value is sent by leaving its key out (the plot shows
# a hole); the schema therefore does not list number keys as required.

_AXES3: Final = ("x", "y", "z")
_AXES4: Final = ("x", "y", "z", "w")
_BRANCHES: Final = tuple(f"b{i}" for i in range(1, 13))  # branch forces b1..b12
_SIGMA: Final = ("tilt", "yaw")
# Optional objects of the view topic (added after version 1): left out when empty.
_VIEW_OPTIONAL: Final[tuple[tuple[str, tuple[str, ...]], ...]] = (
    ("specific_force", _AXES3), ("eps_body", _AXES3), ("attitude_sigma", _SIGMA),
)

_NUMBER: Final[dict[str, Any]] = {"type": "number"}


def _obj_schema(keys: tuple[str, ...], description: str) -> dict[str, Any]:
    return {"type": "object", "description": description,
            "properties": {k: _NUMBER for k in keys}}


VIEW_JSON_SCHEMA: Final[dict[str, Any]] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "sixaxis.ViewSample",
    "description": "One decimated decoder sample (at most 200 Hz) for live plots. "
                   "A number that is NaN is left out of its object.",
    "type": "object",
    "properties": {
        "header": {
            "type": "object",
            "properties": {
                "stamp": {"type": "object", "description": "UTC time of the sample",
                          "properties": {"sec": {"type": "integer"},
                                         "nsec": {"type": "integer"}},
                          "required": ["sec", "nsec"]},
                "seq": {"type": "integer"},
                "first_sample": {"type": "integer",
                                 "description": "index of this sample in the acquisition"},
                "rate_hz": {"type": "number", "description": "view rate after decimation, Hz",
                            "minimum": 0, "maximum": VIEW_MAX_RATE_HZ},
                "utc_ns": {"type": "integer"},
                "mono_ns": {"type": "integer"},
                "source": {"type": "string"},
                "schema_version": {"type": "integer", "const": SCHEMA_VERSION},
                "publish_mono_ns": {"type": "integer",
                                    "description": "CLOCK_MONOTONIC ns at publish (optional)"},
            },
            "required": ["stamp", "seq", "first_sample", "rate_hz", "utc_ns", "mono_ns",
                         "source", "schema_version"],
        },
        "units": {"type": "object",
                  "properties": {k: {"type": "string"} for k in m.UNITS[TOPIC_VIEW]}},
        "acc": _obj_schema(_AXES3, "pedestal linear acceleration, ground frame, m/s^2"),
        "eps": _obj_schema(_AXES3, "pedestal angular acceleration, ground frame, rad/s^2"),
        "body_rate": _obj_schema(_AXES3, "angular rate, pedestal frame, rad/s"),
        "quat": _obj_schema(_AXES4, "orientation R01 of the pedestal, [x, y, z, w]"),
        "residual_max": {"type": "number",
                         "description": "max |normalised compatibility residual|"},
        "flags": {"type": "integer", "minimum": 0, "description": "decoder flag bits"},
        "forces_n": _obj_schema(_BRANCHES, "branch axial forces b1..b12, N "
                                           "(empty when not known)"),
        "specific_force": _obj_schema(_AXES3, "specific force R01^T (a - g), pedestal frame, "
                                              "m/s^2 (optional)"),
        "eps_body": _obj_schema(_AXES3, "angular acceleration, pedestal frame, rad/s^2 "
                                        "(optional)"),
        "attitude_sigma": _obj_schema(_SIGMA, "1-sigma attitude uncertainty, tilt and yaw, "
                                              "rad (optional)"),
    },
    "required": ["header", "units", "acc", "eps", "body_rate", "quat", "flags", "forces_n"],
}


def _num_obj(name: str, values: Any, keys: tuple[str, ...]) -> dict[str, float]:
    vals = list(values)
    if len(vals) != len(keys):
        raise EncodeError(f"field {name!r}: {len(vals)} entries, expected {len(keys)}")
    out = {}
    for k, x in zip(keys, vals, strict=True):
        f = _check_float_out(name, x)
        if not math.isnan(f):  # JSON has no NaN: leave the key out
            out[k] = f
    return out


def view_to_dict(s: ViewSample) -> dict[str, Any]:
    """ViewSample -> the JSON object of the view topic (see VIEW_JSON_SCHEMA)."""
    h = _header_out(s.header)
    h["stamp"] = {"sec": h["utc_ns"] // 1_000_000_000, "nsec": h["utc_ns"] % 1_000_000_000}
    forces = list(s.forces_n)
    if len(forces) not in (0, 12):
        raise EncodeError(f"field 'forces_n': {len(forces)} entries, expected 0 or 12")
    d: dict[str, Any] = {
        "header": h,
        "units": m.UNITS[TOPIC_VIEW],
        "acc": _num_obj("acc", s.acc, _AXES3),
        "eps": _num_obj("eps", s.eps, _AXES3),
        "body_rate": _num_obj("body_rate", s.body_rate, _AXES3),
        "quat": _num_obj("quat", s.quat, _AXES4),
        "flags": _check_int_out("flags", s.flags),
        "forces_n": _num_obj("forces_n", forces, _BRANCHES) if forces else {},
    }
    for name, keys in _VIEW_OPTIONAL:
        values = list(getattr(s, name))
        if values:
            d[name] = _num_obj(name, values, keys)
    r = _check_float_out("residual_max", s.residual_max)
    if not math.isnan(r):
        d["residual_max"] = r
    return d


def _is_num(v: Any) -> bool:
    return type(v) in (int, float)


def _check_view(d: Any, err: type[ValueError]) -> None:
    """The checks of VIEW_JSON_SCHEMA, by hand (no jsonschema dependency)."""
    if not isinstance(d, dict):
        raise err("view sample must be a JSON object")
    for key in VIEW_JSON_SCHEMA["required"]:
        if key not in d:
            raise err(f"view: missing field {key!r}")
    h = d["header"]
    if not isinstance(h, dict):
        raise err("view: header must be an object")
    for key in VIEW_JSON_SCHEMA["properties"]["header"]["required"]:
        if key not in h:
            raise err(f"view: header: missing field {key!r}")
    if h["schema_version"] != SCHEMA_VERSION:
        raise err(f"schema version {h['schema_version']!r}, this codec handles version "
                  f"{SCHEMA_VERSION}")
    for key in ("seq", "first_sample", "utc_ns", "mono_ns", "publish_mono_ns"):
        if key not in h and key == "publish_mono_ns":
            continue  # optional
        if type(h[key]) is not int or not _I64_MIN <= h[key] <= _I64_MAX:
            raise err(f"view: header.{key} must be a 64-bit integer")
    if not _is_num(h["rate_hz"]) or not 0 <= h["rate_hz"] <= VIEW_MAX_RATE_HZ:
        raise err(f"view: header.rate_hz must be a number in [0, {VIEW_MAX_RATE_HZ:g}]")
    if type(h["source"]) is not str:
        raise err("view: header.source must be a string")
    for key, keys in (("acc", _AXES3), ("eps", _AXES3), ("body_rate", _AXES3),
                      ("quat", _AXES4), ("forces_n", _BRANCHES), *_VIEW_OPTIONAL):
        if key not in d and key not in VIEW_JSON_SCHEMA["required"]:
            continue
        v = d[key]
        if not isinstance(v, dict) or not all(_is_num(v[k]) for k in keys if k in v):
            raise err(f"view: {key} must be an object of numbers ({', '.join(keys)})")
    if "residual_max" in d and not _is_num(d["residual_max"]):
        raise err("view: residual_max must be a number")
    if type(d["flags"]) is not int or not 0 <= d["flags"] <= _I64_MAX:
        raise err("view: flags must be a non-negative integer")


def encode_view(sample: dict[str, Any]) -> bytes:
    """One view sample (the JSON object of VIEW_JSON_SCHEMA) -> compact UTF-8 JSON."""
    _check_view(sample, EncodeError)
    try:
        return json.dumps(sample, separators=(",", ":"), allow_nan=False).encode()
    except (TypeError, ValueError) as exc:
        raise EncodeError(f"view sample is not JSON-serialisable: {exc}") from exc


def _loads_view(data: bytes) -> dict[str, Any]:
    try:
        d = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise DecodeError(f"not valid UTF-8 JSON: {exc}") from exc
    _check_view(d, DecodeError)
    return dict(d)


def _view_from_dict(d: dict[str, Any]) -> ViewSample:
    h = d["header"]
    header = Header(seq=h["seq"], first_sample=h["first_sample"], rate_hz=float(h["rate_hz"]),
                    utc_ns=h["utc_ns"], mono_ns=h["mono_ns"], source=h["source"],
                    schema_version=SCHEMA_VERSION,
                    publish_mono_ns=h.get("publish_mono_ns", PUBLISH_MONO_NS_DEFAULT))

    def nums(obj: dict[str, Any], keys: tuple[str, ...]) -> list[float]:
        return [float(obj[k]) if k in obj else math.nan for k in keys]

    return ViewSample(
        header=header,
        acc=nums(d["acc"], _AXES3),
        eps=nums(d["eps"], _AXES3),
        body_rate=nums(d["body_rate"], _AXES3),
        quat=nums(d["quat"], _AXES4),
        residual_max=float(d.get("residual_max", math.nan)),
        flags=d["flags"],
        forces_n=nums(d["forces_n"], _BRANCHES) if d["forces_n"] else [],
        **{name: nums(d[name], keys) for name, keys in _VIEW_OPTIONAL if name in d},
    )


def decode_view(data: bytes) -> ViewSample:
    """Shorthand for decode("view", data)."""
    msg = decode(TOPIC_VIEW, data)
    assert isinstance(msg, ViewSample)
    return msg


def view_samples(block: DecodedBlock, forces: ForceBlock | None = None,
                 max_rate_hz: float = VIEW_MAX_RATE_HZ) -> Iterator[ViewSample]:
    """Decimate a decoded block to view samples of at most `max_rate_hz`.

    Keeps the samples whose acquisition index is a multiple of the decimation
    step, so consecutive blocks decimate seamlessly without carried state.
    `forces`, when given, must be the force block of the same samples. The
    yielded samples have seq 0: the Publisher numbers them.
    """
    h = block.header
    n = len(block.acc)
    max_rate_hz = min(max_rate_hz, VIEW_MAX_RATE_HZ)
    step = max(1, math.ceil(h.rate_hz / max_rate_hz)) if h.rate_hz > 0 else 1
    rate = h.rate_hz / step if h.rate_hz > 0 else 0.0
    newtons = None
    if forces is not None and forces.header.first_sample == h.first_sample:
        newtons = forces.newtons()
    start = (-h.first_sample) % step
    dt_ns = 1e9 / h.rate_hz if h.rate_hz > 0 else 0.0
    optional = [(name, getattr(block, name)) for name, _ in _VIEW_OPTIONAL]
    for i in range(start, n, step):
        off = round(i * dt_ns)
        res = block.residuals[i]
        extra = {name: [float(x) for x in arr[i]] for name, arr in optional if arr is not None}
        yield ViewSample(
            header=Header(seq=0, first_sample=h.first_sample + i, rate_hz=rate,
                          utc_ns=h.utc_ns + off, mono_ns=h.mono_ns + off, source=h.source),
            acc=[float(x) for x in block.acc[i]],
            eps=[float(x) for x in block.eps[i]],
            body_rate=[float(x) for x in block.body_rate[i]],
            quat=[float(x) for x in block.quat[i]],
            residual_max=float(np.max(np.abs(res))) if res.size else math.nan,
            flags=int(block.flags[i]),
            forces_n=[float(x) for x in newtons[i]] if newtons is not None and i < len(newtons)
            else [],
            **extra,
        )
