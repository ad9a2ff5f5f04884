"""Wire messages -> per-sample Foxglove messages, shared by the live bridge and the export.

Foxglove decodes json, protobuf, flatbuffer, ros1 and cdr, not the daemon's CBOR, so
each block is split into one message per sample:

- /decoded (JSON, schema sixaxis.DecodedSample): one decoded sample: a, e (ground
  frame), specific force, e and rate (pedestal frame), attitude and its sigma, health.
- /forces (sixaxis.ForcesSample): the 12 branch forces of a sample (N), saturation.
- /imu (sixaxis.ImuSample): one reference-IMU sample.
- /reference, /error (sixaxis.ReferenceSample, ErrorSample): the simulated truth of a
  sim:// source, and decoded - truth with eq. 39's per-axis % of the truth's range.
- /tf (protobuf foxglove.FrameTransform): the attitude, ground -> pedestal, per sample.
- /tf_static (foxglove.FrameTransform): world (z up) -> ground, from the gravity vector.
- /status (protobuf foxglove.Log): status messages and gap records.

Per-sample channels carry at most `max_rate_hz` messages per second: above it the
samples whose index is a multiple of the decimation factor are kept, and the channel's
metadata states the rates (`sample_rate_hz`, `rate_hz`, `decimation`). A channel is
created with the first message of its stream, when its rate is known.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import foxglove
import numpy as np
import numpy.typing as npt
from foxglove.channels import FrameTransformChannel, LogChannel
from foxglove.messages import FrameTransform, Log, LogLevel, Quaternion, Timestamp, Vector3

from decoder.health import FLAG_NAMES, channels_flagged
from decoder.simulate import Scenario
from wire.messages import DecodedBlock, ForceBlock, Gap, ImuBlock, Message, Status

F64 = npt.NDArray[np.float64]

TOPIC_DECODED = "/decoded"
TOPIC_FORCES = "/forces"
TOPIC_IMU = "/imu"
TOPIC_REFERENCE = "/reference"
TOPIC_ERROR = "/error"
TOPIC_TF = "/tf"
TOPIC_TF_STATIC = "/tf_static"
TOPIC_STATUS = "/status"
FRAME_WORLD, FRAME_GROUND, FRAME_PEDESTAL = "world", "ground", "pedestal"

# --- JSON Schemas -----------------------------------------------------------------------

_NUM: dict[str, Any] = {"type": ["number", "null"]}  # null: NaN / not measured
_BOOL: dict[str, Any] = {"type": "boolean"}
_TIMESTAMP: dict[str, Any] = {
    "type": "object", "description": "sample time (host UTC)",
    "properties": {"sec": {"type": "integer", "minimum": 0},
                   "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
    "required": ["sec", "nsec"],
}


def _vec(description: str, keys: str | tuple[str, ...] = "xyz") -> dict[str, Any]:
    return {"type": "object", "description": description,
            "properties": {k: _NUM for k in keys}, "required": list(keys)}


def _array(items: dict[str, Any], n: int, description: str) -> dict[str, Any]:
    return {"type": "array", "items": items, "minItems": n, "maxItems": n,
            "description": description}


def _schema(title: str, description: str, properties: dict[str, Any]) -> dict[str, Any]:
    props = {"timestamp": _TIMESTAMP,
             "sample": {"type": "integer", "description": "sample index in the acquisition"},
             **properties}
    return {"title": title, "description": description, "type": "object",
            "properties": props, "required": list(props)}


DECODED_SCHEMA = _schema("sixaxis.DecodedSample", "one decoded sample of the accelerometer", {
    "acc": _vec("linear acceleration a, ground frame, m/s^2"),
    "eps": _vec("angular acceleration e, ground frame, rad/s^2"),
    "specific_force": _vec("specific force R01^T (a - g), pedestal frame, m/s^2"),
    "eps_body": _vec("angular acceleration, pedestal frame, rad/s^2"),
    "body_rate": _vec("angular rate, pedestal frame, rad/s"),
    "quat": _vec("attitude R01 (pedestal in ground), quaternion", "xyzw"),
    "attitude_sigma": _vec("1-sigma of the attitude: tilt and yaw, rad", ("tilt", "yaw")),
    "residual_max": {**_NUM, "description": "max |normalised compatibility residual|"},
    "flags": {"type": "integer", "minimum": 0, "description": "decoder.health flag bits"},
    "health": {"type": "object", "description": "the flag bits by name",
               "properties": {name: _BOOL for name in FLAG_NAMES.values()},
               "required": list(FLAG_NAMES.values())},
    "channel_flagged": _array(_BOOL, 12, "channels the sample's flags implicate"),
})
FORCES_SCHEMA = _schema("sixaxis.ForcesSample", "the 12 axial branch forces of one sample", {
    "f_n": _array(_NUM, 12, "axial forces, N, positive pedestal -> mass (branches 1..12)"),
    "saturated": _array(_BOOL, 12, "channel at its range limit"),
})
IMU_SCHEMA = _schema("sixaxis.ImuSample", "one reference-IMU sample, IMU frame", {
    "acc": _vec("acceleration, m/s^2"),
    "gyro": _vec("angular rate, rad/s"),
    "quat": _vec("the IMU's own attitude quaternion (null when absent)", "xyzw"),
    "mag": _vec("magnetic field, uT (null when absent)"),
    "temperature_c": {**_NUM, "description": "degC"},
    "device_ns": {"type": "integer", "description": "device time, ns (-1: none)"},
})
REFERENCE_SCHEMA = _schema("sixaxis.ReferenceSample", "the simulated truth of a sim:// source", {
    "acc": _vec("linear acceleration a, ground frame, m/s^2"),
    "eps": _vec("angular acceleration e, ground frame, rad/s^2"),
})
ERROR_SCHEMA = _schema("sixaxis.ErrorSample", "decoded minus simulated truth", {
    "acc": _vec("decoded - true linear acceleration, ground frame, m/s^2"),
    "eps": _vec("decoded - true angular acceleration, ground frame, rad/s^2"),
    "acc_pct": _vec("|decoded - true| / (max - min of the truth) per axis, % (eq. 39)"),
    "eps_pct": _vec("|decoded - true| / (max - min of the truth) per axis, % (eq. 39)"),
})
SCHEMAS: dict[str, dict[str, Any]] = {
    TOPIC_DECODED: DECODED_SCHEMA, TOPIC_FORCES: FORCES_SCHEMA, TOPIC_IMU: IMU_SCHEMA,
    TOPIC_REFERENCE: REFERENCE_SCHEMA, TOPIC_ERROR: ERROR_SCHEMA,
}
_FRAMES = {TOPIC_DECODED: "ground and pedestal", TOPIC_FORCES: "branches", TOPIC_IMU: "imu",
           TOPIC_REFERENCE: FRAME_GROUND, TOPIC_ERROR: FRAME_GROUND, TOPIC_TF: FRAME_GROUND}

# --- conversion helpers -------------------------------------------------------------------


def _rows(a: npt.ArrayLike) -> list[Any]:
    """Rows as Python lists, NaN/inf as None (JSON has no NaN)."""
    arr = np.asarray(a, dtype=np.float64)
    out: list[Any] = arr.tolist()
    if not np.isfinite(arr).all():
        if arr.ndim == 1:
            return [v if math.isfinite(v) else None for v in out]
        out = [[v if math.isfinite(v) else None for v in row] for row in out]
    return out


def _xyz(row: Sequence[Any], keys: str | tuple[str, ...] = "xyz") -> dict[str, Any]:
    return dict(zip(keys, row, strict=True))


def _stamp(ns: int) -> dict[str, int]:
    sec, nsec = divmod(ns, 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _nan_rows(n: int, width: int) -> list[Any]:
    return [[None] * width for _ in range(n)]


def up_rotation(gravity: Sequence[float]) -> tuple[float, float, float, float]:
    """Quaternion [x, y, z, w] turning the ground frame's up (-g) onto a z-up world's +z."""
    g = np.asarray(gravity, dtype=float)
    norm = float(np.linalg.norm(g))
    if not norm > 0:
        return (0.0, 0.0, 0.0, 1.0)
    up = -g / norm
    z = np.array([0.0, 0.0, 1.0])
    c = float(up @ z)
    if c < -1 + 1e-12:  # up is -z: half a turn about x
        return (1.0, 0.0, 0.0, 0.0)
    axis = np.cross(up, z)
    q = np.array([*axis, 1.0 + c])
    q /= np.linalg.norm(q)
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


class Reference:
    """The truth of a simulated source, for the /reference and /error channels.

    eq. 39 divides by the truth's range per axis: taken over `span_s` seconds from
    `start_s` (the export: the recording's span; the bridge: its first minute), on the
    sample clock (t = index / rate)."""

    def __init__(self, scenario: Scenario, span_s: float, start_s: float = 0.0) -> None:
        self.scenario = scenario
        self.span_s = span_s
        self.start_s = start_s
        self._ranges: dict[float, tuple[F64, F64]] = {}

    def ranges(self, rate_hz: float) -> tuple[F64, F64]:
        """(acc range, eps range) per axis, 1 where the truth is constant (eq. 39)."""
        if rate_hz in self._ranges:
            return self._ranges[rate_hz]
        first = round(self.start_s * rate_hz)
        n = max(2, int(self.span_s * rate_hz) + 1)
        lo_a = lo_e = np.full(3, np.inf)
        hi_a = hi_e = np.full(3, -np.inf)
        for start in range(0, n, 1_000_000):  # bounded memory on long recordings
            t = (first + np.arange(start, min(n, start + 1_000_000))) / rate_hz
            a, e = self.scenario.acc(t), self.scenario.eps(t)
            lo_a, hi_a = np.minimum(lo_a, a.min(0)), np.maximum(hi_a, a.max(0))
            lo_e, hi_e = np.minimum(lo_e, e.min(0)), np.maximum(hi_e, e.max(0))
        out = (np.where(hi_a - lo_a > 0, hi_a - lo_a, 1.0),
               np.where(hi_e - lo_e > 0, hi_e - lo_e, 1.0))
        self._ranges[rate_hz] = out
        return out

    def at(self, index: npt.NDArray[np.int64], rate_hz: float) -> tuple[F64, F64]:
        t = index / rate_hz
        return self.scenario.acc(t), self.scenario.eps(t)


# --- the channels ---------------------------------------------------------------------


@dataclass
class _Stream:
    """A per-sample channel once its rate is known."""

    channel: Any  # foxglove.Channel or FrameTransformChannel
    step: int  # keep samples whose index is a multiple of step
    rate_hz: float


_LEVELS = {"info": LogLevel.Info, "warning": LogLevel.Warning, "error": LogLevel.Error}


class FoxgloveChannels:
    """Per-sample Foxglove channels on a `foxglove.Context`; `publish(msg)` logs one wire
    message to every sink of that context (a WebSocket server, an MCAP writer).

    `max_rate_hz` 0: every sample. `reference`: the truth of a sim:// source (adds the
    /reference and /error channels). `skip_unwatched`: build no message for a channel
    that no sink subscribes (the bridge without a client spends nothing)."""

    def __init__(self, context: foxglove.Context, *, max_rate_hz: float = 0.0,
                 gravity: Sequence[float] = (9.80665, 0.0, 0.0),
                 reference: Reference | None = None, skip_unwatched: bool = False) -> None:
        self.context = context
        self.max_rate_hz = max_rate_hz
        self.reference = reference
        self.skip_unwatched = skip_unwatched
        self.gravity = tuple(float(v) for v in gravity)
        self.counters: dict[str, int] = {}  # Foxglove messages logged per topic
        self._streams: dict[str, _Stream] = {}
        self.status = LogChannel(TOPIC_STATUS, context=context)
        self.tf_static = FrameTransformChannel(
            TOPIC_TF_STATIC, context=context,
            metadata={"description": "world (z up) -> ground frame {O0} of the paper, from "
                      "the configured gravity vector"})

    # -- channel bookkeeping ---------------------------------------------------------
    def _stream(self, topic: str, rate_hz: float, source: str) -> _Stream:
        st = self._streams.get(topic)
        if st is not None:
            return st
        step = 1
        if self.max_rate_hz > 0 and rate_hz > self.max_rate_hz:
            step = math.ceil(rate_hz / self.max_rate_hz - 1e-9)
        rate = rate_hz / step if rate_hz > 0 else 0.0
        metadata = {"sample_rate_hz": f"{rate_hz:g}", "rate_hz": f"{rate:g}",
                    "decimation": str(step), "source": source,
                    "frame": _FRAMES.get(topic, "")}
        channel: Any
        if topic == TOPIC_TF:
            channel = FrameTransformChannel(topic, context=self.context, metadata=metadata)
        else:
            channel = foxglove.Channel(topic, schema=SCHEMAS[topic], context=self.context,
                                       metadata=metadata)
        st = self._streams[topic] = _Stream(channel, step, rate)
        return st

    def channel_metadata(self, topic: str) -> dict[str, str] | None:
        st = self._streams.get(topic)
        return None if st is None else dict(st.channel.metadata())

    def _wanted(self, st: _Stream) -> bool:
        return not self.skip_unwatched or bool(st.channel.has_sinks())

    def _count(self, topic: str, n: int) -> None:
        if n:
            self.counters[topic] = self.counters.get(topic, 0) + n

    @staticmethod
    def _keep(first: int, n: int, step: int) -> npt.NDArray[np.int64]:
        """Positions in a block of the samples kept: absolute index a multiple of step, so
        the decimation is the same across blocks, restarts and channels."""
        start = (-first) % step
        return np.arange(start, n, step, dtype=np.int64)

    @staticmethod
    def _times(utc_ns: int, rate_hz: float, pos: npt.NDArray[np.int64]) -> list[int]:
        if rate_hz <= 0:
            return [utc_ns] * len(pos)
        return [utc_ns + round(int(p) * 1e9 / rate_hz) for p in pos]

    # -- publishing ---------------------------------------------------------------------
    def publish(self, msg: Message) -> int:
        """Log `msg` as Foxglove messages; the number logged (view topics: none)."""
        if isinstance(msg, DecodedBlock):
            return self._decoded(msg)
        if isinstance(msg, ForceBlock):
            return self._forces(msg)
        if isinstance(msg, ImuBlock):
            return self._imu(msg)
        if isinstance(msg, Status):
            counters = " ".join(f"{k}={v}" for k, v in msg.counters.items())
            return self._log(msg.header.utc_ns, _LEVELS.get(msg.level, LogLevel.Unknown),
                             msg.component, msg.text + (f" [{counters}]" if counters else ""))
        if isinstance(msg, Gap):
            return self._log(msg.header.utc_ns, LogLevel.Warning, "gap",
                             f"{msg.stream}: {msg.lost} samples lost before sample "
                             f"{msg.header.first_sample} ({msg.reason})")
        return 0

    def publish_static(self, utc_ns: int) -> None:
        """The world -> ground transform (the bridge repeats it for late clients)."""
        x, y, z, w = up_rotation(self.gravity)
        self.tf_static.log(FrameTransform(
            timestamp=Timestamp(*divmod(utc_ns, 1_000_000_000)),
            parent_frame_id=FRAME_WORLD, child_frame_id=FRAME_GROUND,
            translation=Vector3(x=0.0, y=0.0, z=0.0),
            rotation=Quaternion(x=x, y=y, z=z, w=w)), log_time=utc_ns)
        self._count(TOPIC_TF_STATIC, 1)

    def _log(self, utc_ns: int, level: LogLevel, name: str, text: str) -> int:
        self.status.log(Log(timestamp=Timestamp(*divmod(utc_ns, 1_000_000_000)), level=level,
                            message=text, name=name), log_time=utc_ns)
        self._count(TOPIC_STATUS, 1)
        return 1

    def _json(self, st: _Stream, topic: str, times: list[int], messages: list[dict[str, Any]]
              ) -> int:
        for t, m in zip(times, messages, strict=True):
            # allow_nan=False: a NaN that slipped through fails here, not in Foxglove
            data = json.dumps(m, allow_nan=False, separators=(",", ":")).encode()
            st.channel.log(data, log_time=t)
        self._count(topic, len(messages))
        return len(messages)

    def _decoded(self, msg: DecodedBlock) -> int:
        h = msg.header
        n = int(msg.acc.shape[0])
        sd = self._stream(TOPIC_DECODED, h.rate_hz, h.source)
        tf = self._stream(TOPIC_TF, h.rate_hz, h.source)
        pos = self._keep(h.first_sample, n, sd.step)
        want_d, want_tf = self._wanted(sd), self._wanted(tf)
        if not pos.size or not (want_d or want_tf or self.reference is not None) \
                or h.rate_hz <= 0:
            return 0
        times = self._times(h.utc_ns, h.rate_hz, pos)
        index = h.first_sample + pos
        quat = _rows(msg.quat[pos])
        done = 0
        if want_d:
            done += self._json(sd, TOPIC_DECODED, times, self._decoded_rows(msg, pos, index,
                                                                            times, quat))
        if want_tf:
            for t, q in zip(times, quat, strict=True):
                if None in q:
                    continue  # no attitude (a NaN sample): no transform
                tf.channel.log(FrameTransform(
                    timestamp=Timestamp(*divmod(t, 1_000_000_000)),
                    parent_frame_id=FRAME_GROUND, child_frame_id=FRAME_PEDESTAL,
                    translation=Vector3(x=0.0, y=0.0, z=0.0),
                    rotation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])), log_time=t)
                done += 1
                self._count(TOPIC_TF, 1)
        if self.reference is not None:
            done += self._truth(msg, pos, index, times)
        return done

    @staticmethod
    def _decoded_rows(msg: DecodedBlock, pos: npt.NDArray[np.int64],
                      index: npt.NDArray[np.int64], times: list[int], quat: list[Any]
                      ) -> list[dict[str, Any]]:
        k = len(pos)

        def opt(a: F64 | None, width: int) -> list[Any]:
            return _nan_rows(k, width) if a is None else _rows(a[pos])

        acc, eps, rate = _rows(msg.acc[pos]), _rows(msg.eps[pos]), _rows(msg.body_rate[pos])
        sf, eb = opt(msg.specific_force, 3), opt(msg.eps_body, 3)
        sigma = opt(msg.attitude_sigma, 2)
        with np.errstate(invalid="ignore"):
            res = msg.residuals[pos]
            rmax = _rows(np.where(np.isnan(res).all(1), np.nan,
                                  np.nanmax(np.abs(np.where(np.isnan(res), -np.inf, res)),
                                            axis=1)) if res.size else np.full(k, np.nan))
        flags = msg.flags[pos].astype(np.int64).tolist()
        flagged = channels_flagged(msg.flags[pos]).tolist()
        names = list(FLAG_NAMES.items())
        out = []
        for j in range(k):
            f = flags[j]
            out.append({
                "timestamp": _stamp(times[j]), "sample": int(index[j]),
                "acc": _xyz(acc[j]), "eps": _xyz(eps[j]), "specific_force": _xyz(sf[j]),
                "eps_body": _xyz(eb[j]), "body_rate": _xyz(rate[j]),
                "quat": _xyz(quat[j], "xyzw"),
                "attitude_sigma": _xyz(sigma[j], ("tilt", "yaw")),
                "residual_max": rmax[j], "flags": f,
                "health": {name: bool(f & bit) for bit, name in names},
                "channel_flagged": flagged[j],
            })
        return out

    def _truth(self, msg: DecodedBlock, pos: npt.NDArray[np.int64],
               index: npt.NDArray[np.int64], times: list[int]) -> int:
        assert self.reference is not None
        h = msg.header
        sr = self._stream(TOPIC_REFERENCE, h.rate_hz, "simulated truth of " + h.source)
        se = self._stream(TOPIC_ERROR, h.rate_hz, h.source)
        want_r, want_e = self._wanted(sr), self._wanted(se)
        if not (want_r or want_e):
            return 0
        ref_a, ref_e = self.reference.at(index, h.rate_hz)
        acc_range, eps_range = self.reference.ranges(h.rate_hz)
        done = 0
        if want_r:
            ra, re_ = _rows(ref_a), _rows(ref_e)
            done += self._json(sr, TOPIC_REFERENCE, times, [
                {"timestamp": _stamp(t), "sample": int(i), "acc": _xyz(a), "eps": _xyz(e)}
                for t, i, a, e in zip(times, index, ra, re_, strict=True)])
        if want_e:
            da, de = msg.acc[pos] - ref_a, msg.eps[pos] - ref_e
            pa = _rows(100.0 * np.abs(da) / acc_range)
            pe = _rows(100.0 * np.abs(de) / eps_range)
            done += self._json(se, TOPIC_ERROR, times, [
                {"timestamp": _stamp(t), "sample": int(i), "acc": _xyz(a), "eps": _xyz(e),
                 "acc_pct": _xyz(p), "eps_pct": _xyz(q)}
                for t, i, a, e, p, q in zip(times, index, _rows(da), _rows(de), pa, pe,
                                            strict=True)])
        return done

    def _forces(self, msg: ForceBlock) -> int:
        h = msg.header
        n = int(msg.volts.shape[0])
        st = self._stream(TOPIC_FORCES, h.rate_hz, h.source)
        pos = self._keep(h.first_sample, n, st.step)
        if not pos.size or not self._wanted(st):
            return 0
        times = self._times(h.utc_ns, h.rate_hz, pos)
        forces = _rows((msg.volts[pos] - msg.offset_v) * msg.scale_n_per_v)
        sat = msg.saturated[pos].astype(bool).tolist()
        return self._json(st, TOPIC_FORCES, times, [
            {"timestamp": _stamp(t), "sample": int(h.first_sample + p), "f_n": f,
             "saturated": s}
            for t, p, f, s in zip(times, pos.tolist(), forces, sat, strict=True)])

    def _imu(self, msg: ImuBlock) -> int:
        h = msg.header
        n = int(msg.acc.shape[0])
        st = self._stream(TOPIC_IMU, h.rate_hz, h.source)
        pos = self._keep(h.first_sample, n, st.step) if h.first_sample >= 0 else np.arange(n)
        if not pos.size or not self._wanted(st):
            return 0
        if h.rate_hz > 0:
            times = self._times(h.utc_ns, h.rate_hz, pos)
        else:
            times = [int(v) for v in msg.host_ns[pos]]
        mag = _nan_rows(len(pos), 3) if msg.mag is None else _rows(msg.mag[pos])
        acc, gyro, quat = _rows(msg.acc[pos]), _rows(msg.gyro[pos]), _rows(msg.quat[pos])
        temp, dev = _rows(msg.temperature_c[pos]), msg.device_ns[pos].tolist()
        first = max(h.first_sample, 0)
        return self._json(st, TOPIC_IMU, times, [
            {"timestamp": _stamp(times[j]), "sample": first + int(p),
             "acc": _xyz(acc[j]), "gyro": _xyz(gyro[j]), "quat": _xyz(quat[j], "xyzw"),
             "mag": _xyz(mag[j]), "temperature_c": temp[j], "device_ns": int(dev[j])}
            for j, p in enumerate(pos.tolist())])


