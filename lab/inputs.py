"""Open a recording for a lab tool; every problem is one line naming what is missing.

`open_run(path, need=[...])` reads the configuration stored in the file, builds the
sensor model of its preset, loads the sampled topics as arrays and, for a recording
of the `sim://` source, can simulate the truth. A missing topic, a truncated file, a
configuration or preset the file's reader cannot use raise `LabInputError`, whose
text is the one line a tool prints.
"""

from __future__ import annotations

import tomllib
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from config.daemon import ConfigError, DaemonConfig, from_dict
from decoder.model import SensorModel
from decoder.simulate import Motion, Scenario
from recording import reader
from wire.messages import TOPIC_DECODED, TOPIC_FORCES, TOPIC_IMU

F64 = npt.NDArray[np.float64]

# What each topic means to a user, for the "no ... topic" messages.
TOPIC_WHAT = {
    TOPIC_FORCES: "raw forces (the acquisition was not recorded)",
    TOPIC_IMU: "reference IMU samples (acquire.imu was empty, or the IMU was silent)",
    TOPIC_DECODED: "decoded motion (the decoder was not running)",
}


class LabInputError(ValueError):
    """A recording a lab tool cannot use; str() is one line naming the file and the cause."""


@dataclass
class Run:
    """One recording, opened for a lab tool."""

    path: Path
    info: reader.RecordingInfo
    config: DaemonConfig
    model: SensorModel
    rate_hz: float  # force sample rate (the raw/forces headers)
    topics: dict[str, reader.TopicData] = field(default_factory=dict)

    def has(self, topic: str) -> bool:
        return topic in self.topics and len(self.topics[topic]) > 0

    def __getitem__(self, topic: str) -> reader.TopicData:
        try:
            return self.topics[topic]
        except KeyError:
            raise LabInputError(_missing(self.path, topic)) from None

    @property
    def is_sim(self) -> bool:
        return self.config.acquire.daq.startswith("sim://")

    @property
    def gravity(self) -> F64:
        if self.config.sensor.gravity is not None:
            return np.asarray(self.config.sensor.gravity, dtype=float)
        return np.asarray(self.model.g, dtype=float)

    def force_times(self) -> F64:
        """Force sample times in s on the force sample clock (index / rate)."""
        return np.asarray(self[TOPIC_FORCES].sample_index / self.rate_hz, dtype=float)

    def sim_scenario(self) -> Scenario | None:
        """The simulated scenario (with its rest period) of a recording of the sim://
        source, or None. Its `acc(t)` is the true ground-frame acceleration, analytic and
        cheap; `sim_truth` also integrates the orientation."""
        return sim_scenario(self.config)

    def sim_truth(self, sample_index: npt.NDArray[np.int64] | None = None) -> Motion | None:
        """The simulated motion at the force sample indices (or at `sample_index`), or
        None when the recording is not of the sim:// source."""
        scenario = sim_scenario(self.config)
        if scenario is None:
            return None
        from decoder.simulate import simulate

        idx = self[TOPIC_FORCES].sample_index if sample_index is None else sample_index
        n = int(idx.max()) + 1 if idx.size else 0
        m = simulate(scenario, self.rate_hz, n / self.rate_hz)
        return Motion(t=m.t[idx], acc=m.acc[idx], eps=m.eps[idx], quat=m.quat[idx],
                      body_rate=m.body_rate[idx])


def sim_scenario(cfg: DaemonConfig) -> Scenario | None:
    """The simulated motion of a configuration whose acquire.daq is `sim://` (else None):
    its scenario, delayed by the URL's rest_s, on the force sample clock (t = index / rate)."""
    if not cfg.acquire.daq.startswith("sim://"):
        return None
    from config.urls import parse
    from daq.sim import OPTIONS, SCHEME, USAGE
    from decoder.simulate import SCENARIOS

    url = parse(cfg.acquire.daq, SCHEME, OPTIONS, USAGE)
    return SCENARIOS[url.target].delayed(url.options["rest_s"])


def _missing(path: Path, topic: str) -> str:
    return f"{path}: no {topic} topic: the recording holds no {TOPIC_WHAT.get(topic, topic)}"


def open_run(path: str | Path, need: Iterable[str] = (TOPIC_FORCES,),
             want: Iterable[str] = (), *, allow_truncated: bool = False,
             preset: str | None = None) -> Run:
    """Open `path`, loading the topics in `need` (an error if absent) and `want` (if there).

    `preset` overrides the sensor preset stored in the file (a wrong one is an error
    naming the known presets)."""
    p = Path(path)
    facts, cfg, model = open_facts(p, allow_truncated=allow_truncated, preset=preset)
    needed = list(dict.fromkeys(need))
    topics = list(dict.fromkeys([*needed, *want]))
    try:  # nothing asked for: no pass over the file (a tool that streams it itself)
        data = reader.load(p, topics=topics, allow_truncated=allow_truncated) if topics else {}
    except reader.RecordingError as exc:
        raise LabInputError(str(exc).splitlines()[0]) from None
    for t in needed:
        if t not in data or len(data[t]) == 0:
            raise LabInputError(_missing(p, t))
    rate = _rate_of(p, allow_truncated)
    return Run(path=p, info=facts, config=cfg, model=model, rate_hz=rate, topics=data)


def open_facts(path: str | Path, need: Iterable[str] = (), *, allow_truncated: bool = False,
               preset: str | None = None) -> tuple[reader.RecordingInfo, DaemonConfig,
                                                   SensorModel]:
    """The checks of `open_run` without loading any topic, for tools that stream a file:
    its facts (summary, metadata, attachments), stored configuration and sensor model.
    A topic of `need` without messages (by the summary's counts) is an error."""
    p = Path(path)
    if not p.exists():
        raise LabInputError(f"{p}: no such file")
    if p.is_dir():
        raise LabInputError(f"{p}: is a folder, not a recording (.mcap file)")
    try:
        complete = reader.is_complete(p)
        if not complete and not allow_truncated:
            with open(p, "rb") as f:
                if f.read(len(reader.MAGIC)) != reader.MAGIC:
                    raise LabInputError(f"{p}: not an MCAP file (bad magic)")
            raise LabInputError(
                f"{p}: truncated recording (no footer); run `sixaxis recover {p}` first")
        facts = reader.info(p, allow_truncated=allow_truncated)
    except reader.RecordingError as exc:
        raise LabInputError(str(exc).splitlines()[0]) from None
    except OSError as exc:
        raise LabInputError(f"{p}: cannot read: {exc.strerror or exc}") from None
    cfg = _config_of(p, facts)
    model = _model_of(p, preset or cfg.sensor.preset, preset is not None)
    for t in dict.fromkeys(need):
        if facts.message_counts.get(t, 0) == 0:
            raise LabInputError(_missing(p, t))
    return facts, cfg, model


def _config_of(p: Path, facts: reader.RecordingInfo) -> DaemonConfig:
    text = facts.config_text
    if not text:
        raise LabInputError(f"{p}: no config.toml attachment: not a recording of the sixaxis "
                            "recorder, or one written before configurations were stored")
    try:
        data = tomllib.loads(text)
        return from_dict(data, f"{p}:config.toml")
    except tomllib.TOMLDecodeError as exc:
        raise LabInputError(f"{p}: its config.toml attachment is not valid TOML: {exc}") from None
    except ConfigError as exc:
        first = exc.problems[0] if exc.problems else str(exc)
        raise LabInputError(f"{p}: its stored configuration is not valid here: {first}") from None


def _model_of(p: Path, name: str, explicit: bool) -> SensorModel:
    from config.presets import load_model, names

    if name not in names():
        where = "--preset" if explicit else f"{p}: sensor.preset"
        raise LabInputError(f"{where} {name!r}: unknown sensor preset (known: "
                            f"{', '.join(names())})")
    return load_model(name)


def _rate_of(p: Path, allow_truncated: bool) -> float:
    """The force sample rate: the header of the first raw/forces (else decoded) message."""
    for topic in (TOPIC_FORCES, TOPIC_DECODED):
        for msg in reader.iter_messages(p, topics=[topic], allow_truncated=allow_truncated):
            return float(msg.header.rate_hz)
    return 0.0
