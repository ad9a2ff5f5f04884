"""The fused filter's update interval is a time (AttitudeConfig.update_hz), resolved to
samples of the stream's rate: the same accuracy at two rates, the 1 kHz result unchanged,
snapshots of another interval refused, the daemon's config key validated."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import decoder
from config import daemon
from config.daemon import ConfigError
from decoder import AttitudeConfig, StreamDecoder, forward_forces
from decoder.metrics import attitude_error
from decoder.simulate import SCENARIOS, MotionStream

MODEL = decoder.SensorModel(mass=0.5, half_edge=0.021, branch_length=0.024, stiffness=2.07e8)
NOISE_1K = 4e-4  # N RMS per branch at 1 kHz: the sim:// DAQ's 0.2 mV


def test_the_interval_resolves_to_samples_of_the_rate() -> None:
    cfg = AttitudeConfig()
    assert cfg.update_hz == 20.0 and cfg.update_every is None
    assert [cfg.samples_per_update(r) for r in (1000.0, 20000.0, 200000.0)] == [50, 1000, 10000]
    # a rate that is not a multiple: the nearest whole number of samples
    assert AttitudeConfig(update_hz=30.0).samples_per_update(1000.0) == 33
    # update_every, when set, overrides the time
    assert AttitudeConfig(update_every=7).samples_per_update(200000.0) == 7
    assert AttitudeConfig.wt901(update_hz=10.0).samples_per_update(1000.0) == 100
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="update_hz"):
            AttitudeConfig(update_hz=bad)
    with pytest.raises(ValueError, match="update_every"):
        AttitudeConfig(update_every=0)
    with pytest.raises(ValueError, match="update_hz 2000 is above the sample rate 1000"):
        StreamDecoder(MODEL, 1000.0, attitude_config=AttitudeConfig(update_hz=2000.0))


def _noisy(rate: float, seconds: float, noise_n: float) -> tuple[np.ndarray, np.ndarray]:
    m = MotionStream(SCENARIOS["paper-table1"], rate).next(round(seconds * rate))
    f = forward_forces(MODEL, m.acc, m.eps, m.quat)
    f += np.random.default_rng(3).normal(0.0, noise_n, f.shape)
    return f, m.quat


def test_the_default_at_1khz_is_the_old_50_samples_to_the_bit() -> None:
    f, _ = _noisy(1000.0, 3.0, NOISE_1K)
    new = decoder.decode(MODEL, f, 1000.0)
    old = decoder.decode(MODEL, f, 1000.0, attitude_config=AttitudeConfig(update_every=50))
    for name in ("quat", "acc", "attitude_sigma"):
        assert np.array_equal(getattr(new, name), getattr(old, name)), name


def test_a_time_interval_gives_the_same_tilt_at_two_rates() -> None:
    """Same motion, the same noise density (per-sample noise x sqrt(rate ratio)), 20 s
    without IMU: the tilt error on the common 1 kHz grid of sample times agrees within
    30 % RMS at 1 and 10 kHz (one update every 50 and every 500 samples). Measured (seed
    3): 0.486 / 0.408 deg (every 50 samples at 10 kHz, 200 updates a second: 0.393).
    BENCHMARKS.md has 200 kHz."""
    seconds = 20.0
    tilt = {}
    for rate in (1000.0, 10000.0):
        step = round(rate / 1000.0)
        f, q_true = _noisy(rate, seconds, NOISE_1K * math.sqrt(rate / 1000.0))
        r = decoder.decode(MODEL, f, rate)
        t, _ = attitude_error(r.quat[::step], q_true[::step], MODEL.g)
        after = slice(5000, None)  # past the start transient
        tilt[rate] = math.degrees(math.sqrt(float(np.mean(t[after] ** 2))))
    assert 0.05 < tilt[1000.0] < 1.0  # the filter does bound the tilt (integrate: tens of deg)
    assert abs(tilt[10000.0] / tilt[1000.0] - 1.0) <= 0.3, tilt


def test_a_snapshot_of_another_interval_is_refused_by_name() -> None:
    f, _ = _noisy(1000.0, 1.0, NOISE_1K)
    first = StreamDecoder(MODEL, 1000.0)
    out = first.push(f)
    state = json.loads(json.dumps(first.attitude_state()))
    assert state["update_every"] == 50  # stored resolved, whatever set it
    same = StreamDecoder(MODEL, 1000.0, attitude_config=AttitudeConfig(update_every=50))
    same.set_state(out.quat[-1], out.body_rate[-1], attitude_state=state)  # the same 50
    other = StreamDecoder(MODEL, 1000.0, attitude_config=AttitudeConfig(update_hz=10.0))
    with pytest.raises(ValueError, match=r"another rate or update interval \(1000 Hz, an "
                                         r"update every 50 samples; this stream: 1000 Hz, "
                                         r"every 100\)"):
        other.set_state(out.quat[-1], out.body_rate[-1], attitude_state=state)
    faster = StreamDecoder(MODEL, 2000.0)  # 20 Hz too, but another rate
    with pytest.raises(ValueError, match="another rate or update interval"):
        faster.set_state(out.quat[-1], out.body_rate[-1], attitude_state=state)


def test_config_key_is_validated_and_reaches_the_filter() -> None:
    from sixaxis.decode import DecodeService

    cfg = daemon.from_dict({"decoder": {"attitude_update_hz": 10}})
    assert cfg.decoder.attitude_update_hz == 10.0
    assert DecodeService(cfg).attitude_config.update_hz == 10.0
    assert daemon.load(None).decoder.attitude_update_hz == 20.0
    for bad, expect in ((0, "expected a number in (0, 1000]"),
                        (5000.0, "expected a number in (0, 1000]"),
                        ("fast", "expected a number")):
        with pytest.raises(ConfigError) as info:
            daemon.from_dict({"decoder": {"attitude_update_hz": bad}}, "d.toml")
        text = str(info.value)
        assert "d.toml" in text and "decoder.attitude_update_hz" in text, text
        assert expect in text and repr(bad) in text, text
