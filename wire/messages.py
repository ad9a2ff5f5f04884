"""Message types shared by every process (the contract between them).

Each message is a dataclass with a `Header`. Arrays are numpy arrays with the
dtype and shape given in the field comment; units are SI and named in
`UNITS`. Encoding to bytes (and back) lives in `wire.codec`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import numpy.typing as npt

SCHEMA_VERSION = 1

# Topic names: one per message type (the view topic is JSON, see wire.codec).
TOPIC_FORCES = "raw/forces"
TOPIC_IMU = "raw/imu"
TOPIC_DECODED = "decoded"
TOPIC_STATUS = "status"
TOPIC_GAP = "gap"
TOPIC_VIEW = "view"

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
U32 = npt.NDArray[np.uint32]
BOOL = npt.NDArray[np.bool_]


def now_ns() -> tuple[int, int]:
    """Host clocks as (UTC ns, monotonic ns), read together."""
    return time.time_ns(), time.monotonic_ns()


@dataclass
class Header:
    """Fields every message carries."""

    seq: int  # per-topic sequence number, starts at 0, +1 per message
    first_sample: int  # index of the first sample in the acquisition (-1 when not sampled)
    rate_hz: float  # sample rate of the block (0 when not sampled)
    utc_ns: int  # host UTC time of the first sample (or of the event), ns since epoch
    mono_ns: int  # host CLOCK_MONOTONIC at the same instant, ns
    source: str = ""  # who produced it (e.g. "sim://paper-table1", "nidaqmx://Dev1/ai0:11")
    schema_version: int = SCHEMA_VERSION
    # Optional (added without a version change): CLOCK_MONOTONIC ns when the publisher
    # sent it (set by wire.bus.Publisher), so a client can measure latency; -1 = not sent.
    publish_mono_ns: int = -1

    def sample_mono_ns(self, i: int) -> int:
        """CLOCK_MONOTONIC time of the block's sample `i` (docs/messages.md section 3.1);
        `rate_hz` must be > 0. For latencies: now minus that of the last sample."""
        return self.mono_ns + round(i * 1e9 / self.rate_hz)


@dataclass
class ForceBlock:
    """Raw branch signals: 12 channels as acquired, plus the scale to newtons."""

    TOPIC: ClassVar[str] = TOPIC_FORCES
    header: Header
    volts: F64  # (N, 12) float64, volts at the DAQ input
    scale_n_per_v: F64  # (12,) float64, newtons per volt (calibration sensitivity)
    offset_v: F64  # (12,) float64, volts subtracted before scaling
    saturated: BOOL  # (N, 12) bool, channel at its range limit

    def newtons(self) -> F64:
        """Branch axial forces (N, 12) in newtons, positive pedestal -> mass."""
        return (self.volts - self.offset_v) * self.scale_n_per_v


@dataclass
class ImuBlock:
    """Reference IMU samples (one or more), body frame of the IMU."""

    TOPIC: ClassVar[str] = TOPIC_IMU
    header: Header
    host_ns: I64  # (N,) int64 host UTC receive time of each sample
    device_ns: I64  # (N,) int64 device time (ns) where the protocol has one, else -1
    acc: F64  # (N, 3) m/s^2 (NaN where the frame did not carry it)
    gyro: F64  # (N, 3) rad/s
    quat: F64  # (N, 4) [x, y, z, w] (NaN where absent)
    temperature_c: F64  # (N,) degC (NaN where absent)
    # Optional fields (added without a version change; a reader fills the default shown
    # when a message lacks them, and None here means "not sent").
    sample_mono_ns: I64 | None = None  # (N,) int64 sample time, CLOCK_MONOTONIC (-1 unknown)
    read_mono_ns: I64 | None = None  # (N,) int64 monotonic time of the completing read (-1)
    mag: F64 | None = None  # (N, 3) magnetic field, IMU frame, unit in UNITS (NaN absent)
    pressure_pa: F64 | None = None  # (N,) Pa (NaN absent)


@dataclass
class DecodedBlock:
    """Decoder output for a block of samples."""

    TOPIC: ClassVar[str] = TOPIC_DECODED
    header: Header
    acc: F64  # (N, 3) m/s^2, pedestal linear acceleration, ground frame {O0}
    eps: F64  # (N, 3) rad/s^2, pedestal angular acceleration, ground frame
    quat: F64  # (N, 4) [x, y, z, w], orientation R01 of the pedestal
    body_rate: F64  # (N, 3) rad/s, angular rate in the pedestal frame
    residuals: F64  # (N, 6) normalised compatibility residuals (eq. 16)
    flags: U32  # (N,) bit set, see decoder.health flag bits
    method: str = "default"
    # Optional fields (added without a version change, see ImuBlock).
    specific_force: F64 | None = None  # (N, 3) m/s^2, R01^T (a - g), pedestal frame (NaN)
    eps_body: F64 | None = None  # (N, 3) rad/s^2, angular acceleration, pedestal frame (NaN)
    attitude_sigma: F64 | None = None  # (N, 2) rad, 1-sigma tilt and yaw uncertainty (NaN)
    attitude: str = "integrate"  # attitude estimator: "integrate" | "fused"


@dataclass
class Status:
    """Health and service status (events and periodic counters)."""

    TOPIC: ClassVar[str] = TOPIC_STATUS
    header: Header
    level: str  # "info" | "warning" | "error"
    component: str  # "acquire", "decoder", "recorder", "imu", ...
    text: str
    counters: dict[str, int] = field(default_factory=dict)
    channel_ok: list[bool] = field(default_factory=list)  # 12 entries when known


@dataclass
class Gap:
    """Samples lost before `header.first_sample` (marker, no data)."""

    TOPIC: ClassVar[str] = TOPIC_GAP
    header: Header
    stream: str  # topic whose samples were lost, e.g. "raw/forces"
    lost: int  # number of samples lost (estimate where the device cannot tell)
    reason: str  # e.g. "daq buffer overflow (-200279)"


@dataclass
class ViewSample:
    """One decimated sample for live plots (topic "view", JSON, at most 200 Hz).

    `header.first_sample` is the index of this sample in the acquisition and
    `header.rate_hz` the rate of the view stream after decimation.
    """

    TOPIC: ClassVar[str] = TOPIC_VIEW
    header: Header
    acc: list[float]  # 3 entries, m/s^2, ground frame (NaN allowed: sent as null)
    eps: list[float]  # 3 entries, rad/s^2, ground frame
    body_rate: list[float]  # 3 entries, rad/s, pedestal frame
    quat: list[float]  # 4 entries [x, y, z, w]
    residual_max: float  # max |normalised compatibility residual| of the sample
    flags: int  # decoder flag bits of the sample
    forces_n: list[float] = field(default_factory=list)  # 12 branch forces (N), or empty
    specific_force: list[float] = field(default_factory=list)  # 3 entries m/s^2, or empty
    eps_body: list[float] = field(default_factory=list)  # 3 entries rad/s^2, or empty
    attitude_sigma: list[float] = field(default_factory=list)  # [tilt, yaw] rad, or empty


Message = ForceBlock | ImuBlock | DecodedBlock | Status | Gap | ViewSample

# Units of the Header fields (the same for every topic).
HEADER_UNITS: dict[str, str] = {
    "first_sample": "sample", "rate_hz": "Hz", "utc_ns": "ns", "mono_ns": "ns",
    "publish_mono_ns": "ns",
}

UNITS: dict[str, dict[str, str]] = {
    TOPIC_FORCES: {"volts": "V", "scale_n_per_v": "N/V", "offset_v": "V"},
    TOPIC_IMU: {"acc": "m/s^2", "gyro": "rad/s", "quat": "1", "temperature_c": "degC",
                "host_ns": "ns", "device_ns": "ns", "sample_mono_ns": "ns",
                "read_mono_ns": "ns", "mag": "uT", "pressure_pa": "Pa"},
    TOPIC_DECODED: {"acc": "m/s^2", "eps": "rad/s^2", "quat": "1", "body_rate": "rad/s",
                    "residuals": "1", "specific_force": "m/s^2", "eps_body": "rad/s^2",
                    "attitude_sigma": "rad"},
    TOPIC_STATUS: {},
    TOPIC_GAP: {"lost": "sample"},
    TOPIC_VIEW: {"acc": "m/s^2", "eps": "rad/s^2", "body_rate": "rad/s", "quat": "1",
                 "residual_max": "1", "forces_n": "N", "specific_force": "m/s^2",
                 "eps_body": "rad/s^2", "attitude_sigma": "rad"},
}
