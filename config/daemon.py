"""The daemon's configuration file (TOML): load, validate, report every error at once.

Every error names the file, the dotted key, the expected type and the bad value,
in the manner of coverage.py and scikit-build-core, so a person fixes the file
in one pass. Unknown keys are errors too: a typo must not be silently ignored.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from config.tomlfile import read_toml

IMU_MODELS = ("table3", "table3-dph", "wt901")  # reference-IMU error models the fused filter knows
DEFAULT_RAW_ENDPOINT = "tcp://127.0.0.1:5600"
DEFAULT_DECODED_ENDPOINT = "tcp://127.0.0.1:5601"
DEFAULT_RECORDER_STATUS_ENDPOINT = "tcp://127.0.0.1:5602"


class ConfigError(ValueError):
    """One or more problems in a configuration file; `problems` lists them all."""

    def __init__(self, path: str, problems: list[str]) -> None:
        self.path = path
        self.problems = problems
        lines = "\n".join(f"  {p}" for p in problems)
        n = len(problems)
        super().__init__(f"{path}: {n} configuration error{'s' if n != 1 else ''}:\n{lines}")


@dataclass
class SensorSection:
    """Which sensor model the decoder and the simulator use."""

    preset: str = "paper-sim"  # a name from config/presets (see `sixaxis presets`)
    gravity: list[float] | None = None  # overrides the preset's gravity vector, m/s^2


@dataclass
class AcquireSection:
    daq: str = "sim://paper-table1?rate=1000&ac=false"
    imu: str = "sim://paper-table1?rate=200"  # "" for no reference IMU
    calibration: str = ""  # path of a calibration TOML; "" = the source's default
    endpoint: str = DEFAULT_RAW_ENDPOINT  # where raw topics are published
    wait_subscribers: int = 0  # start the sources once this many subscribers are in (<= 30 s)


@dataclass
class DecoderSection:
    method: str = "default"  # "default" or "paper"
    endpoint: str = DEFAULT_DECODED_ENDPOINT  # where decoded/status/view are published
    leak_hz: float = 0.0  # body-rate leak corner frequency; 0 = off
    tare_seconds: float = 0.0  # seconds at rest averaged for the tare at start; 0 = off
    view_rate_hz: float = 50.0  # per-sample JSON view topic rate (<= 200)
    attitude: str = "fused"  # "fused" (gyro and gravity updates) or "integrate" (forces only)
    # The fused filter's updates per second, at any sample rate (AttitudeConfig.update_hz:
    # 20 = every 50 samples at 1 kHz, every 10,000 at 200 kHz; docs/decoder.md).
    attitude_update_hz: float = 20.0
    # Longest a force block is held for the IMU samples of its time span (see
    # docs/decode-service.md: the acquire loop's 50 ms poll, a 20 ms IMU batch and the USB
    # serial latency timer, ~16 ms, add up to ~90 ms in the worst case).
    imu_wait_ms: float = 100.0
    imu_gap_ms: float = 500.0  # no IMU sample for this long (sample time): no-IMU mode
    imu_mount: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 1.0])  # IMU->pedestal
    # After a restart or gap the samples carry FLAG_RESET while the attitude is not
    # known to this accuracy (fused: its 1-sigma; integrate: the bridging error bound).
    reset_sigma_deg: float = 1.0
    # The reference IMU, for the fused filter and the clock-offset estimate.
    imu_rate_hz: float = 200.0  # its sample rate (its internal low-pass runs there)
    imu_bandwidth_hz: float = 20.0  # its low-pass corner (Table 3: 20 Hz)
    # Its error model, which tunes the fused filter: "table3" (the paper's IMU), "table3-dph"
    # (the same, its zero instability read as 6 deg/h: docs/imu.md) or "wt901" (a WitMotion
    # WT901 / MPU-9250: a far more stable gyro; docs/decoder.md).
    imu_model: str = "table3"
    imu_gyro_range_dps: float = 0.0  # its gyro range; 0 = the imu_model's (300 or 2000)
    # IMU timestamps minus the true sample times, subtracted before fusion; with
    # imu_offset_auto the online estimate (status imu.offset_us) replaces it once confident.
    imu_offset_ms: float = 0.0
    imu_offset_auto: bool = True
    # A restarted decoder waits up to this long for the recorder's file to hold the samples
    # it missed, and decodes them from there (nothing lost); 0 = bridge the gap instead.
    catch_up_s: float = 4.0


@dataclass
class RecorderSection:
    enabled: bool = True
    directory: str = "recordings"
    rotate_mb: float = 1024.0
    rotate_minutes: float = 60.0
    keep_gb: float = 0.0  # delete the oldest recordings beyond this total; 0 = keep all
    status_endpoint: str = DEFAULT_RECORDER_STATUS_ENDPOINT  # the recorder's status; "" = none
    compression: str = "zstd"  # chunk compression: "zstd", "lz4" or "none"
    zstd_level: int = 3  # zstd level, 1 (fastest) .. 22 (smallest); 3 = zstd's default
    chunk_mb: float = 8.0  # a chunk is closed at this size (or at the 1 s flush)


@dataclass
class BusSection:
    curve_dir: str = ""  # folder of CurveZMQ keys (sixaxis keygen); "" = plain TCP
    allow_insecure: bool = False  # plain TCP on a non-loopback address
    # Every publisher keeps its last backlog_s seconds (at most backlog_mb MB) and serves
    # them beside its endpoint (tcp port + 1000): a restarted recorder catches up.
    backlog_s: float = 30.0  # 0 = no backlog
    backlog_mb: float = 256.0
    # The acquisition's and the decoder's publishers wait for a subscriber whose queue is
    # full (ZMQ_XPUB_NODROP) instead of dropping: for a replay as fast as possible
    # (replay://...?speed=0), where the slowest service sets the pace and nothing is
    # lost. Never with hardware: a stalled client would stall the acquisition.
    lossless: bool = False


@dataclass
class ServiceSection:
    status_period_s: float = 1.0  # period of the status topic and of watchdog pings
    # Folder of the services' small state files (stream continuity, decoder checkpoints);
    # relative like recorder.directory (the systemd units run in /var/lib/sixaxis).
    state_dir: str = "state"
    # `sixaxis run` gives up when a service fails restart_burst times within
    # restart_interval_s (like the units' StartLimitBurst / StartLimitIntervalSec).
    restart_burst: int = 10
    restart_interval_s: float = 300.0
    stop_timeout_s: float = 15.0  # per service, like the units' TimeoutStopSec


@dataclass
class FoxgloveSection:
    """The Foxglove bridge (`sixaxis foxglove`; docs/foxglove.md)."""

    enabled: bool = False  # `sixaxis run` starts the bridge too
    # The Foxglove WebSocket protocol has no authentication: a non-loopback host needs
    # allow_remote = true (or tunnel the loopback port over SSH, docs/foxglove.md).
    host: str = "127.0.0.1"
    port: int = 8765  # the Foxglove app's default
    allow_remote: bool = False
    max_rate_hz: float = 1000.0  # per-sample channels are decimated above this rate


def state_directory(cfg: DaemonConfig) -> Path:
    """The absolute folder of the state files (service.state_dir, resolved).

    A relative path is taken from the working folder (the units' WorkingDirectory,
    /var/lib/sixaxis, or where `sixaxis run` was started: its services inherit it);
    "" means systemd's $STATE_DIRECTORY (StateDirectory=), else recorder.directory."""
    text = cfg.service.state_dir
    if not text:
        systemd_dirs = os.environ.get("STATE_DIRECTORY", "")
        text = systemd_dirs.split(":")[0] if systemd_dirs else cfg.recorder.directory
    return Path(text).expanduser().resolve()


@dataclass
class DaemonConfig:
    sensor: SensorSection = field(default_factory=SensorSection)
    acquire: AcquireSection = field(default_factory=AcquireSection)
    decoder: DecoderSection = field(default_factory=DecoderSection)
    recorder: RecorderSection = field(default_factory=RecorderSection)
    bus: BusSection = field(default_factory=BusSection)
    service: ServiceSection = field(default_factory=ServiceSection)
    foxglove: FoxgloveSection = field(default_factory=FoxgloveSection)
    path: str = "<defaults>"  # where it was loaded from

    def to_toml(self) -> str:
        """The configuration in force, as TOML text (stored in every recording)."""
        out: list[str] = [f"# loaded from {self.path}"]
        for f in fields(self):
            if f.name == "path":
                continue
            out.append(f"\n[{f.name}]")
            for key, value in asdict(getattr(self, f.name)).items():
                if value is not None:
                    out.append(f"{key} = {_toml_value(value)}")
        return "\n".join(out) + "\n"


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    text = str(value).replace("\\", "\\\\").replace('"', '\\"')
    return f'"{text}"'


_TYPE_NAMES = {str: "a string", float: "a number", bool: "a boolean (true/false)"}


def _check(value: Any, annotation: str, key: str, errors: list[str]) -> Any:
    """Check `value` against the annotation text of a dataclass field; return it converted."""
    if annotation == "str":
        if isinstance(value, str):
            return value
        errors.append(f"{key}: expected {_TYPE_NAMES[str]}, got {value!r}")
    elif annotation == "float":
        # bool is an int in Python: reject it explicitly.
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        errors.append(f"{key}: expected {_TYPE_NAMES[float]}, got {value!r}")
    elif annotation == "int":
        if isinstance(value, int) and not isinstance(value, bool) and value >= 0:
            return value
        errors.append(f"{key}: expected a whole number >= 0, got {value!r}")
    elif annotation == "bool":
        if isinstance(value, bool):
            return value
        errors.append(f"{key}: expected {_TYPE_NAMES[bool]}, got {value!r}")
    elif annotation == "list[float]":  # length checked by the section's semantic checks
        if isinstance(value, list) and all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in value
        ):
            return [float(v) for v in value]
        errors.append(f"{key}: expected a list of numbers, got {value!r}")
    elif annotation == "list[float] | None":
        ok = (
            isinstance(value, list)
            and len(value) == 3
            and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
        )
        if ok:
            return [float(v) for v in value]
        errors.append(f"{key}: expected a list of 3 numbers, got {value!r}")
    else:  # pragma: no cover - a new field type must be handled above
        raise TypeError(f"unhandled field type {annotation}")
    return None


def _decoder_checks(d: DecoderSection, errors: list[str]) -> None:
    """The decoder section's IMU, attitude and continuity keys."""
    if d.attitude not in ("fused", "integrate"):
        errors.append(f"decoder.attitude: expected 'fused' or 'integrate', got {d.attitude!r}")
    if not (math.isfinite(d.attitude_update_hz) and 0 < d.attitude_update_hz <= 1000):
        errors.append(f"decoder.attitude_update_hz: expected a number in (0, 1000] (updates "
                      f"per second), got {d.attitude_update_hz!r}")
    for key in ("imu_wait_ms", "imu_gap_ms"):
        v = getattr(d, key)
        if not (math.isfinite(v) and 0 <= v <= 10_000):
            errors.append(f"decoder.{key}: expected a number in [0, 10000] (ms), got {v!r}")
    if not (math.isfinite(d.catch_up_s) and 0 <= d.catch_up_s <= 8):  # the watchdog is 10 s
        errors.append(f"decoder.catch_up_s: expected a number in [0, 8] (s), got {d.catch_up_s!r}")
    if not (math.isfinite(d.imu_offset_ms) and abs(d.imu_offset_ms) <= 1000):
        errors.append(f"decoder.imu_offset_ms: expected a number in [-1000, 1000] (ms), "
                      f"got {d.imu_offset_ms!r}")
    if d.imu_gap_ms < d.imu_wait_ms:
        errors.append(f"decoder.imu_gap_ms: expected at least decoder.imu_wait_ms "
                      f"({d.imu_wait_ms:g}), got {d.imu_gap_ms!r}")
    q = d.imu_mount
    norm = math.sqrt(sum(v * v for v in q)) if len(q) == 4 else 0.0
    if len(q) != 4 or not (math.isfinite(norm) and abs(norm - 1.0) < 1e-3):
        errors.append(f"decoder.imu_mount: expected a unit quaternion [x, y, z, w] "
                      f"(IMU to pedestal rotation), got {q!r}")
    if d.imu_model not in IMU_MODELS:
        errors.append(f"decoder.imu_model: expected one of {', '.join(map(repr, IMU_MODELS))}, "
                      f"got {d.imu_model!r}")
    if d.imu_gyro_range_dps < 0:
        errors.append(f"decoder.imu_gyro_range_dps: expected 0 (the model's) or a number > 0, "
                      f"got {d.imu_gyro_range_dps!r}")
    for key in ("imu_rate_hz", "imu_bandwidth_hz"):
        v = getattr(d, key)
        if not (math.isfinite(v) and v > 0):
            errors.append(f"decoder.{key}: expected a number > 0, got {v!r}")
    if 0 < d.imu_rate_hz <= 2 * d.imu_bandwidth_hz:
        errors.append(f"decoder.imu_bandwidth_hz: expected less than half of "
                      f"decoder.imu_rate_hz ({d.imu_rate_hz:g}), got {d.imu_bandwidth_hz!r}")
    if not (math.isfinite(d.reset_sigma_deg) and 0 < d.reset_sigma_deg <= 180):
        errors.append(f"decoder.reset_sigma_deg: expected a number in (0, 180], "
                      f"got {d.reset_sigma_deg!r}")


def _semantic_checks(cfg: DaemonConfig, errors: list[str]) -> None:
    """Range checks that the types alone do not express."""
    _decoder_checks(cfg.decoder, errors)
    check_foxglove(cfg.foxglove, errors)
    if cfg.decoder.method not in ("default", "paper"):
        errors.append(f"decoder.method: expected 'default' or 'paper', got {cfg.decoder.method!r}")
    if cfg.decoder.leak_hz < 0:
        errors.append(f"decoder.leak_hz: expected a number >= 0, got {cfg.decoder.leak_hz!r}")
    if cfg.decoder.tare_seconds < 0:
        errors.append(
            f"decoder.tare_seconds: expected a number >= 0, got {cfg.decoder.tare_seconds!r}"
        )
    if not 0 < cfg.decoder.view_rate_hz <= 200:
        errors.append(
            f"decoder.view_rate_hz: expected a number in (0, 200], got {cfg.decoder.view_rate_hz!r}"
        )
    if cfg.recorder.compression not in ("zstd", "lz4", "none"):
        errors.append(f"recorder.compression: expected 'zstd', 'lz4' or 'none', got "
                      f"{cfg.recorder.compression!r}")
    if not 1 <= cfg.recorder.zstd_level <= 22:
        errors.append(f"recorder.zstd_level: expected an integer in [1, 22], got "
                      f"{cfg.recorder.zstd_level!r}")
    for key in ("rotate_mb", "rotate_minutes", "chunk_mb"):
        v = getattr(cfg.recorder, key)
        if v <= 0:
            errors.append(f"recorder.{key}: expected a number > 0, got {v!r}")
    keep, rotate = cfg.recorder.keep_gb, cfg.recorder.rotate_mb
    if keep < 0 or (keep > 0 and keep * 1000 < 2 * rotate):
        errors.append(f"recorder.keep_gb: expected 0 (keep all) or at least two files "
                      f"({2 * rotate / 1000:g} GB with rotate_mb = {rotate:g}), got {keep!r}")
    for key in ("backlog_s", "backlog_mb"):
        v = getattr(cfg.bus, key)
        if v < 0:
            errors.append(f"bus.{key}: expected a number >= 0, got {v!r}")
    if cfg.service.status_period_s <= 0:
        errors.append(
            f"service.status_period_s: expected a number > 0, got {cfg.service.status_period_s!r}"
        )
    for key, url in (("acquire.daq", cfg.acquire.daq), ("acquire.imu", cfg.acquire.imu)):
        if url and "://" not in url:
            errors.append(f"{key}: expected a source URL SCHEME://TARGET[?OPTIONS], got {url!r}")
    if not cfg.acquire.daq:
        errors.append("acquire.daq: expected a source URL, got ''")
    for key, ep in (
        ("acquire.endpoint", cfg.acquire.endpoint),
        ("decoder.endpoint", cfg.decoder.endpoint),
    ):
        if not ep.startswith(("tcp://", "ipc://", "inproc://")):
            errors.append(f"{key}: expected tcp://HOST:PORT or ipc://PATH, got {ep!r}")
    if cfg.acquire.endpoint == cfg.decoder.endpoint:
        errors.append(
            "decoder.endpoint: must differ from acquire.endpoint, both are "
            f"{cfg.acquire.endpoint!r}"
        )


def check_foxglove(fx: FoxgloveSection, errors: list[str]) -> None:
    """The bridge's address and rate; a remote address only when asked for explicitly
    (also run by `sixaxis foxglove` on its command-line overrides)."""
    from wire import bus

    if not 0 <= fx.port <= 65535:
        errors.append(f"foxglove.port: expected a port number in [0, 65535], got {fx.port!r}")
    if not fx.host or any(c in fx.host for c in "/ []"):
        errors.append(f"foxglove.host: expected a host name or IP address, got {fx.host!r}")
    elif not fx.allow_remote and not bus.is_loopback_endpoint(f"tcp://{fx.host}:{fx.port}"):
        errors.append(f"foxglove.host: expected a loopback address (the Foxglove WebSocket "
                      f"protocol has no authentication: set foxglove.allow_remote = true to "
                      f"serve other hosts, or tunnel over SSH), got {fx.host!r}")
    if not (math.isfinite(fx.max_rate_hz) and 0 < fx.max_rate_hz <= 10_000):
        errors.append(f"foxglove.max_rate_hz: expected a number in (0, 10000] (Hz), "
                      f"got {fx.max_rate_hz!r}")


def _endpoint_problem(ep: str) -> str | None:
    """Why `ep` cannot be bound, or None: tcp://HOST:PORT (PORT 0-65535 or *), ipc://PATH."""
    scheme, sep, rest = ep.partition("://")
    if not sep or scheme not in ("tcp", "ipc", "inproc") or not rest:
        return "expected tcp://HOST:PORT or ipc://PATH"
    if scheme == "tcp":
        host, colon, port = rest.rpartition(":")
        if not colon or not host or not (port == "*" or (port.isdigit() and int(port) < 65536)):
            return "expected tcp://HOST:PORT with PORT 0-65535 or *"
    return None


def _service_checks(cfg: DaemonConfig, errors: list[str]) -> None:
    """What `sixaxis run` and the services would reject later: the sources (by the code
    the sources themselves parse with), the sensor preset, the key files, the endpoints,
    the supervisor's limits. `check-config` and every service run these at load."""
    svc = cfg.service
    if svc.restart_burst < 1:
        errors.append(f"service.restart_burst: expected a whole number >= 1, "
                      f"got {svc.restart_burst!r}")
    for key in ("restart_interval_s", "stop_timeout_s"):
        if getattr(svc, key) <= 0:
            errors.append(f"service.{key}: expected a number > 0, got {getattr(svc, key)!r}")
    try:
        from config import presets

        presets.load_model(cfg.sensor.preset)
    except ValueError as exc:
        errors.append(f"sensor.preset: expected a preset name (sixaxis presets), "
                      f"got {cfg.sensor.preset!r}: {exc}")
    if cfg.acquire.daq and "://" in cfg.acquire.daq:
        import daq

        try:
            daq.validate(cfg.acquire.daq, calibration=cfg.acquire.calibration or None,
                         preset=cfg.sensor.preset)
        except (ValueError, OSError, RuntimeError) as exc:  # SourceURLError, DaqUnavailable..
            errors.append(f"acquire.daq: {exc}")
    if cfg.acquire.imu and "://" in cfg.acquire.imu:
        import imu

        try:
            source = imu.open_source(cfg.acquire.imu)  # constructed, never started
            path = getattr(source, "path", None)
            replay = cfg.acquire.imu.lower().startswith("replay:")
            if replay and (path is None or not Path(path).is_file()):
                errors.append(f"acquire.imu: {cfg.acquire.imu!r}: no such recording {path}")
        except (ValueError, OSError, RuntimeError) as exc:
            errors.append(f"acquire.imu: {exc}")
    if cfg.acquire.calibration:
        from config.calibration import resolve

        try:
            resolve(cfg.acquire.calibration)
        except (ValueError, OSError) as exc:
            errors.append(f"acquire.calibration: expected a calibration TOML file, got "
                          f"{cfg.acquire.calibration!r}: {exc}")
    endpoints = [("acquire.endpoint", cfg.acquire.endpoint),
                 ("decoder.endpoint", cfg.decoder.endpoint)]
    if cfg.recorder.status_endpoint:
        endpoints.append(("recorder.status_endpoint", cfg.recorder.status_endpoint))
    from wire import bus

    for key, ep in endpoints:
        problem = _endpoint_problem(ep)
        if problem and key == "recorder.status_endpoint":
            errors.append(f"{key}: {problem} (or \"\" for none), got {ep!r}")
        elif problem and key != "recorder.status_endpoint" and ep.startswith(
                ("tcp://", "ipc://", "inproc://")):
            errors.append(f"{key}: {problem}, got {ep!r}")  # the others: _semantic_checks
        elif (not problem and not cfg.bus.curve_dir and not cfg.bus.allow_insecure
              and not bus.is_loopback_endpoint(ep)):
            errors.append(f"{key}: expected a loopback address without CurveZMQ (set "
                          f"bus.curve_dir, or bus.allow_insecure = true to accept plain TCP), "
                          f"got {ep!r}")
    status = cfg.recorder.status_endpoint
    for key, ep in endpoints[:2]:
        if status == ep and not ep.endswith((":0", ":*")):
            errors.append(f"recorder.status_endpoint: must differ from {key}, both are {ep!r}")
    if cfg.bus.curve_dir:
        d = Path(cfg.bus.curve_dir)
        server, client = bus.server_keys(d), bus.client_keys(d)
        try:  # the files the publishers and subscribers load, with the same checks
            bus.load_secret(server.secret_file)
            bus.load_secret(client.secret_file)
            bus.load_public(client.server_public_file)
            if server.authorized_dir is not None and not server.authorized_dir.is_dir():
                raise bus.KeyFileError(f"authorized keys directory {server.authorized_dir} "
                                       "not found")
        except bus.KeyFileError as exc:
            errors.append(f"bus.curve_dir: expected a folder made by `sixaxis keygen`, got "
                          f"{cfg.bus.curve_dir!r}: {exc}")


def from_dict(data: dict[str, Any], path: str = "<dict>") -> DaemonConfig:
    """Build and validate a configuration from parsed TOML; raise ConfigError with all problems."""
    errors: list[str] = []
    cfg = DaemonConfig(path=path)
    sections = {f.name: f for f in fields(DaemonConfig) if f.name != "path"}
    for name, value in data.items():
        if name not in sections:
            errors.append(f"{name}: unknown section (known: {', '.join(sections)})")
            continue
        if not isinstance(value, dict):
            errors.append(f"{name}: expected a table [{name}], got {value!r}")
            continue
        section = getattr(cfg, name)
        known = {f.name: f for f in fields(section)}
        for key, raw in value.items():
            dotted = f"{name}.{key}"
            if key not in known:
                errors.append(f"{dotted}: unknown key (known: {', '.join(known)})")
                continue
            checked = _check(raw, str(known[key].type), dotted, errors)
            if checked is not None:
                setattr(section, key, checked)
    if not errors:
        _semantic_checks(cfg, errors)
        _service_checks(cfg, errors)
    if errors:
        raise ConfigError(path, errors)
    return cfg


def load(path: str | Path | None) -> DaemonConfig:
    """Load the configuration file at `path`; None gives the built-in simulated defaults."""
    if path is None:
        return DaemonConfig()
    p = Path(path)
    data, problem = read_toml(p)
    if problem:
        raise ConfigError(str(p), [problem])
    return from_dict(data, str(p))
