"""Per-channel calibration of the 12 charge-amplifier channels.

A calibration file is TOML (read with tomllib)::

    [meta]                      # optional, free-form, stored with recordings
    sensor = "prototype-1"

    [[channels]]                # exactly 12 tables, branch 1..12 in order
    name = "f1"                 # optional, default "f<i+1>"
    sensitivity_n_per_v = 5.0   # required, newtons per volt (non-zero)
    offset_v = 0.0              # optional, volts subtracted before scaling
    range_v = 10.0              # optional, input range +-V (DAQ channel limit)

    [imu]                       # optional: the reference IMU's mounting (sixaxis calibrate)
    mount = [0.0, 0.0, 0.0, 1.0]  # IMU->pedestal rotation [x, y, z, w], unit quaternion;
                                # the decode service uses it in place of decoder.imu_mount

    [decoupling]                # optional: a fitted 6x12 decoupling matrix (sixaxis calibrate
    matrix = [[...12...], ...]  # --decoupling): wrench [F_a; F_e] (N) = matrix @ forces (N),
                                # in place of the model's eqs. 1-2; 6 rows of 12 numbers.
                                # Validated and stored; the decoder does not apply it yet.

Validation reports every problem at once, each naming the file, the dotted key,
the expected type and the value found (the style of coverage.py and
scikit-build-core), so one edit fixes a file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from config.tomlfile import read_toml
from wire.messages import BOOL, F64

N_CHANNELS = 12
SATURATION_FRACTION = 0.999  # |v| >= this * range counts as saturated (ADC codes near full scale)


class CalibrationError(ValueError):
    """A calibration file that cannot be used; `errors` lists every problem found."""

    def __init__(self, source: str, errors: list[str]) -> None:
        self.source = source
        self.errors = errors
        lines = "\n".join(f"  {source}: {e}" for e in errors)
        super().__init__(f"invalid calibration {source} ({len(errors)} error(s)):\n{lines}")


@dataclass(frozen=True)
class ChannelCalibration:
    """One channel: volts -> newtons is (v - offset_v) * sensitivity_n_per_v."""

    name: str
    sensitivity_n_per_v: float
    offset_v: float = 0.0
    range_v: float = 10.0


@dataclass(frozen=True)
class Calibration:
    """The 12 channels, in branch order, plus where the values came from."""

    channels: tuple[ChannelCalibration, ...]
    source: str = "default"  # file path, or "default" / "sim charge-amplifier model"
    meta: dict[str, Any] = field(default_factory=dict)
    imu_mount: tuple[float, float, float, float] | None = None  # [imu] mount, IMU->pedestal
    decoupling: tuple[tuple[float, ...], ...] | None = None  # [decoupling] matrix, 6 x 12

    def __post_init__(self) -> None:
        if len(self.channels) != N_CHANNELS:
            raise ValueError(f"expected {N_CHANNELS} channels, got {len(self.channels)}")

    @property
    def scale_n_per_v(self) -> F64:
        return np.array([c.sensitivity_n_per_v for c in self.channels], dtype=np.float64)

    @property
    def offset_v(self) -> F64:
        return np.array([c.offset_v for c in self.channels], dtype=np.float64)

    @property
    def range_v(self) -> F64:
        return np.array([c.range_v for c in self.channels], dtype=np.float64)

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.channels]

    def saturated(self, volts: F64, range_v: F64 | None = None) -> BOOL:
        """(N, 12) flags: the sample is at the channel's range limit (or `range_v` if given)."""
        limit = self.range_v if range_v is None else np.asarray(range_v, dtype=np.float64)
        return np.abs(volts) >= limit * SATURATION_FRACTION

    def to_dict(self) -> dict[str, Any]:
        """A TOML-shaped dict (what a recorder stores next to the data)."""
        out: dict[str, Any] = {
            "meta": dict(self.meta, source=self.source),
            "channels": [
                {"name": c.name, "sensitivity_n_per_v": c.sensitivity_n_per_v,
                 "offset_v": c.offset_v, "range_v": c.range_v}
                for c in self.channels
            ],
        }
        if self.imu_mount is not None:
            out["imu"] = {"mount": list(self.imu_mount)}
        if self.decoupling is not None:
            out["decoupling"] = {"matrix": [list(row) for row in self.decoupling]}
        return out

    def to_toml(self) -> str:
        """The calibration as a file `load_calibration` reads back (for recordings)."""
        lines = [f"# calibration in force (source: {self.source})", "", "[meta]"]
        for key, value in self.meta.items():
            if isinstance(value, str | int | float | bool):
                lines.append(f"{key} = {_toml_value(value)}")
        for c in self.channels:
            lines += ["", "[[channels]]", f"name = {_toml_value(c.name)}",
                      f"sensitivity_n_per_v = {c.sensitivity_n_per_v!r}",
                      f"offset_v = {c.offset_v!r}", f"range_v = {c.range_v!r}"]
        if self.imu_mount is not None:
            lines += ["", "[imu]", "mount = [" + ", ".join(map(repr, self.imu_mount)) + "]"]
        if self.decoupling is not None:
            lines += ["", "[decoupling]", "matrix = ["]
            lines += ["  [" + ", ".join(map(repr, row)) + "]," for row in self.decoupling]
            lines.append("]")
        return "\n".join(lines) + "\n"


def _toml_value(v: str | int | float | bool) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return repr(v)


def uniform(sensitivity_n_per_v: float, offset_v: float = 0.0, range_v: float = 10.0,
            source: str = "default") -> Calibration:
    """The same calibration on all 12 channels."""
    return Calibration(
        tuple(ChannelCalibration(f"f{i + 1}", sensitivity_n_per_v, offset_v, range_v)
              for i in range(N_CHANNELS)),
        source=source,
    )


def default_calibration() -> Calibration:
    """The calibration of the simulator's nominal charge-amplifier chain (used when none given)."""
    from daq.charge_amp import ChargeAmpParams  # lazy: config must not pull daq in at import

    return ChargeAmpParams().calibration()


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _describe(v: object) -> str:
    return f"{v!r} ({type(v).__name__})"


_CHANNEL_KEYS: dict[str, str] = {
    "name": "a string",
    "sensitivity_n_per_v": "a non-zero finite number (N/V)",
    "offset_v": "a finite number (V)",
    "range_v": "a positive finite number (V)",
}


_TABLES = ("meta", "channels", "imu", "decoupling")


def from_dict(data: dict[str, Any], source: str = "<dict>") -> Calibration:
    """Validate a parsed calibration document; raises CalibrationError listing every problem."""
    errors: list[str] = []
    for key in data:
        if key not in _TABLES:
            errors.append(f"{key}: unknown key (known: {', '.join(_TABLES)})")
    meta = data.get("meta", {})
    if not isinstance(meta, dict):
        errors.append(f"meta: expected a table, got {_describe(meta)}")
        meta = {}
    raw = data.get("channels")
    channels: list[ChannelCalibration] = []
    if raw is None:
        errors.append(f"channels: missing, expected an array of {N_CHANNELS} tables ([[channels]])")
        raw = []
    elif not isinstance(raw, list):
        errors.append(f"channels: expected an array of {N_CHANNELS} tables, got {_describe(raw)}")
        raw = []
    elif len(raw) != N_CHANNELS:
        errors.append(f"channels: expected {N_CHANNELS} entries, got {len(raw)}")
    for i, ch in enumerate(raw):
        where = f"channels[{i}]"
        if not isinstance(ch, dict):
            errors.append(f"{where}: expected a table, got {_describe(ch)}")
            continue
        for key in ch:
            if key not in _CHANNEL_KEYS:
                errors.append(f"{where}.{key}: unknown key (known: {', '.join(_CHANNEL_KEYS)})")
        name = ch.get("name", f"f{i + 1}")
        if not isinstance(name, str) or not name:
            errors.append(f"{where}.name: expected {_CHANNEL_KEYS['name']}, got {_describe(name)}")
        values: dict[str, float] = {}
        for key, default in (("sensitivity_n_per_v", None), ("offset_v", 0.0), ("range_v", 10.0)):
            v = ch.get(key, default)
            expected = _CHANNEL_KEYS[key]
            if v is None:
                errors.append(f"{where}.{key}: missing, expected {expected}")
                continue
            ok = _is_number(v) and math.isfinite(float(v))
            if ok and key == "sensitivity_n_per_v":
                ok = float(v) != 0.0
            if ok and key == "range_v":
                ok = float(v) > 0.0
            if not ok:
                errors.append(f"{where}.{key}: expected {expected}, got {_describe(v)}")
                continue
            values[key] = float(v)
        if len(values) == 3 and isinstance(name, str):
            channels.append(ChannelCalibration(name, values["sensitivity_n_per_v"],
                                               values["offset_v"], values["range_v"]))
    mount = _imu_mount(data.get("imu"), errors)
    decoupling = _decoupling(data.get("decoupling"), errors)
    if errors:
        raise CalibrationError(source, errors)
    return Calibration(tuple(channels), source=source, meta=dict(meta), imu_mount=mount,
                       decoupling=decoupling)


def _single_key_table(table: object, name: str, key: str, expected: str,
                      errors: list[str]) -> object | None:
    """The value of the one key of an optional table (None when the table is absent or
    the value is missing, with the problem appended to `errors`)."""
    if table is None:
        return None
    if not isinstance(table, dict):
        errors.append(f"{name}: expected a table, got {_describe(table)}")
        return None
    for k in table:
        if k != key:
            errors.append(f"{name}.{k}: unknown key (known: {key})")
    value = table.get(key)
    if value is None:
        errors.append(f"{name}.{key}: missing, expected {expected}")
    return value


def _imu_mount(table: object, errors: list[str]) -> tuple[float, float, float, float] | None:
    """The optional [imu] table: mount = [x, y, z, w], a unit quaternion (normalised)."""
    expected = "a unit quaternion [x, y, z, w] (IMU to pedestal rotation)"
    q = _single_key_table(table, "imu", "mount", expected, errors)
    if q is None:
        return None
    values = [float(v) for v in q] if isinstance(q, list) and all(map(_is_number, q)) else []
    norm = math.sqrt(sum(v * v for v in values)) if len(values) == 4 else math.nan
    if not (math.isfinite(norm) and abs(norm - 1.0) < 1e-3):
        errors.append(f"imu.mount: expected {expected}, got {_describe(q)}")
        return None
    x, y, z, w = (v / norm for v in values)
    return (x, y, z, w)


def _decoupling(table: object, errors: list[str]) -> tuple[tuple[float, ...], ...] | None:
    """The optional [decoupling] table: matrix = 6 rows of 12 finite numbers."""
    expected = f"6 rows of {N_CHANNELS} finite numbers (wrench N per branch force N)"
    m = _single_key_table(table, "decoupling", "matrix", expected, errors)
    if m is None:
        return None
    if not isinstance(m, list) or len(m) != 6:
        errors.append(f"decoupling.matrix: expected {expected}, got {_describe(m)}")
        return None
    rows: list[tuple[float, ...]] = []
    for i, row in enumerate(m):
        if not (isinstance(row, list) and len(row) == N_CHANNELS
                and all(_is_number(v) and math.isfinite(float(v)) for v in row)):
            errors.append(f"decoupling.matrix[{i}]: expected {N_CHANNELS} finite numbers, "
                          f"got {_describe(row)}")
            continue
        rows.append(tuple(float(v) for v in row))
    return tuple(rows) if len(rows) == 6 else None


def load_calibration(path: str | Path) -> Calibration:
    """Read and validate a calibration TOML file."""
    p = Path(path)
    data, problem = read_toml(p)
    if problem:
        raise CalibrationError(str(p), [problem])
    return from_dict(data, source=str(p))


def resolve(calibration: Calibration | str | Path | None) -> Calibration:
    """A Calibration from an object, a file path, or None (the default)."""
    if calibration is None or calibration == "":
        return default_calibration()
    if isinstance(calibration, Calibration):
        return calibration
    return load_calibration(calibration)
