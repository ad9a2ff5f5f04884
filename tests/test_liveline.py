"""The live line's statistics and width rule (sixaxis/liveline.py), on known blocks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from decoder import health
from decoder import quaternion as quat_ops
from imu.samples import euler_zyx_to_quat
from sixaxis import liveline
from sixaxis.decode import FLAG_RESET
from wire import messages as m

RATE = 1000.0


def _header(first: int, mono_ns: int = 10**12, publish_mono_ns: int = -1) -> m.Header:
    return m.Header(seq=0, first_sample=first, rate_hz=RATE, utc_ns=0, mono_ns=mono_ns,
                    source="test", publish_mono_ns=publish_mono_ns)


def _decoded(first: int, acc: np.ndarray, eps: np.ndarray, *, quat: np.ndarray | None = None,
             flags: np.ndarray | None = None, sigma: np.ndarray | None = None,
             publish_mono_ns: int = -1, mono_ns: int = 10**12) -> m.DecodedBlock:
    n = acc.shape[0]
    q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)) if quat is None else quat
    return m.DecodedBlock(_header(first, mono_ns, publish_mono_ns), acc, eps, q,
                          np.zeros((n, 3)), np.zeros((n, 6)),
                          np.zeros(n, np.uint32) if flags is None else flags,
                          attitude_sigma=sigma)


def _axis_quat(axis: int, deg: float) -> np.ndarray:
    v = np.zeros(3)
    v[axis] = math.radians(deg)
    return quat_ops.from_rotvec(v)


def test_rms_and_peak_are_those_of_the_newest_period_of_samples() -> None:
    rng = np.random.default_rng(1)
    acc = rng.normal(0.0, 10.0, (2730, 3))
    eps = rng.normal(0.0, 300.0, (2730, 3))
    acc[2500] = np.nan  # a NaN sample is left out, not propagated
    stats = liveline.PeriodStats(period_s=1.0)
    sizes = [17, 100, 333, 50, 1000, 230, 1000]  # blocks that straddle the window's start
    first = 0
    for n in sizes:
        stats.take(_decoded(first, acc[first:first + n], eps[first:first + n]))
        first += n
    f = stats.snapshot(elapsed_s=3.0)
    assert f.motion is not None
    a, e = acc[-1000:], eps[-1000:]
    ok = np.isfinite(a).all(axis=1)
    a_norm, e_norm = np.linalg.norm(a[ok], axis=1), np.linalg.norm(e[ok], axis=1)
    assert f.motion.samples == 999
    assert f.motion.a_rms == pytest.approx(np.sqrt(np.mean(a_norm**2)), rel=1e-12)
    assert f.motion.a_peak == pytest.approx(a_norm.max(), rel=1e-12)
    assert f.motion.e_rms == pytest.approx(np.sqrt(np.mean(e_norm**2)), rel=1e-12)
    assert f.motion.e_peak == pytest.approx(e_norm.max(), rel=1e-12)
    assert len(stats.blocks) <= 3  # older blocks are let go


def test_a_new_acquisition_starts_a_new_window() -> None:
    stats = liveline.PeriodStats(period_s=1.0)
    stats.take(_decoded(50_000, np.full((1000, 3), 3.0), np.zeros((1000, 3))))
    stats.take(_decoded(0, np.full((200, 3), 1.0), np.zeros((200, 3))))  # indices from 0
    f = stats.snapshot(1.0)
    assert f.motion is not None and f.motion.samples == 200
    assert f.motion.a_rms == pytest.approx(math.sqrt(3.0))


def test_a_sine_period_gives_amplitude_over_root_two_whatever_the_phase() -> None:
    t = np.arange(3000) / RATE
    for phase in (0.0, 0.7, 2.1):
        acc = np.zeros((3000, 3))
        acc[:, 1] = 19.7 * np.sin(2 * np.pi * 5.0 * t + phase)
        stats = liveline.PeriodStats(period_s=1.0)
        for k in range(0, 3000, 50):
            stats.take(_decoded(k, acc[k:k + 50], acc[k:k + 50] * 26.0))
            f = stats.snapshot(k / RATE)
            if k >= 1000:
                assert f.motion is not None
                assert f.motion.a_rms == pytest.approx(19.7 / math.sqrt(2), rel=1e-9)
                assert f.motion.e_peak == pytest.approx(19.7 * 26.0, rel=1e-3)


def test_attitude_angles_of_known_quaternions() -> None:
    for roll, pitch, yaw in [(10.0, -20.0, 30.0), (-170.0, 45.0, 120.0), (5.0, 89.0, -90.0),
                             (0.0, 0.0, 180.0)]:
        # z vertical: the usual aerospace ZYX angles, checked against imu/samples.py's
        # independent construction of them.
        r, p, y = liveline.euler_deg(euler_zyx_to_quat(roll, pitch, yaw), vertical=2)
        assert (r, p, y) == pytest.approx((roll, pitch, yaw), abs=1e-6 if pitch < 89 else 1e-4)
        # x0 vertical (the paper's ground frame): yaw about x0, then pitch about the new
        # z, then roll about the new y.
        q = quat_ops.multiply(quat_ops.multiply(_axis_quat(0, yaw), _axis_quat(2, pitch)),
                              _axis_quat(1, roll))
        r, p, y = liveline.euler_deg(q, vertical=0)
        assert (r, p, y) == pytest.approx((roll, pitch, yaw), abs=1e-4)
        # -q is the same orientation
        assert liveline.euler_deg(-q, vertical=0) == pytest.approx((r, p, y), abs=1e-9)
    # a yaw about gravity is a yaw, whichever axis is vertical
    for axis in range(3):
        assert liveline.euler_deg(_axis_quat(axis, 25.0), vertical=axis) == pytest.approx(
            (0.0, 0.0, 25.0), abs=1e-9)
    assert liveline.vertical_axis((9.80665, 0.0, 0.0)) == 0
    assert liveline.vertical_axis((0.0, 0.0, -9.8)) == 2
    assert all(math.isnan(x) for x in liveline.euler_deg(np.full(4, np.nan)))


def test_snapshot_attitude_sigma_channels_imu_recorder_and_lags() -> None:
    stats = liveline.PeriodStats(period_s=1.0, vertical=0)
    n = 500
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    quat[-1] = _axis_quat(0, 40.0)  # the newest sample: yaw 40 deg about x0
    sigma = np.tile(np.radians([0.5, 2.0]), (n, 1))
    flags = np.zeros(n, np.uint32)
    flags[:20] = health.FLAG_RESIDUAL | health.FLAG_DEAD | health.channel_flag(2)  # ch3, 4 %
    flags[100] = health.channel_flag(7)  # ch8 in 0.2 % of the samples: still ok
    flags[-1] = health.FLAG_END | FLAG_RESET
    mono = 5 * 10**12
    pub = mono + round((n - 1) * 1e6) + 40_000_000  # published 40 ms after its last sample
    stats.take(_decoded(0, np.zeros((n, 3)), np.zeros((n, 3)), quat=quat, flags=flags,
                        sigma=sigma, publish_mono_ns=pub, mono_ns=mono))
    stats.take(m.ForceBlock(_header(0, mono, mono + round((n - 1) * 1e6) + 7_000_000),
                            np.zeros((n, 12)), np.ones(12), np.zeros(12),
                            np.zeros((n, 12), bool)))
    imu_times = mono + 5_000_000 * np.arange(120)  # 200 Hz on the IMU's own sample times
    for k in (0, 60):  # delivered in two bursts, whenever: the rate is the device's
        stats.take(m.ImuBlock(_header(0), np.zeros(60, np.int64), np.full(60, -1, np.int64),
                              np.zeros((60, 3)), np.zeros((60, 3)), np.zeros((60, 4)),
                              np.zeros(60), sample_mono_ns=imu_times[k:k + 60]))
    mask = [True] * 12
    mask[10] = False  # the decoder masked channel 11
    stats.take(m.Status(_header(-1), "warning", "decoder", "running",
                        {"imu.mode": 1, "imu.offset_applied_us": 714}, mask))
    stats.take(m.Status(_header(-1), "info", "recorder", "recording to /r/sixaxis-x.mcap",
                        {"disk_free_mb": 2048, "lag_max_us": 45_500}))
    stats.take(m.Gap(_header(0), "raw/forces", 10, "test"))
    f = stats.snapshot(elapsed_s=2.0, missed=2)
    assert f.attitude_deg == pytest.approx((0.0, 0.0, 40.0), abs=1e-9)
    assert f.sigma_deg == pytest.approx((0.5, 2.0))
    assert (f.channels_ok, f.channels) == (10, 12)  # ch3 by its flags, ch11 by the mask
    assert f.flags == ["residual", "dead", "ch3", "ch8", "reset"]
    assert f.imu_rate_hz == pytest.approx(200.0) and f.imu_mode == 1
    assert f.imu_offset_ms == pytest.approx(0.714)
    assert f.rec_file == "sixaxis-x.mcap" and f.disk_free_gb == pytest.approx(2.0)
    assert f.lag_acq_ms == pytest.approx(7.0) and f.lag_dec_ms == pytest.approx(40.0)
    assert f.lag_rec_ms == pytest.approx(45.5)
    assert (f.raw, f.decoded, f.imu, f.gaps) == (n, n, 120, 3)
    assert stats.problems == ["decoder: running"]
    line = liveline.format_line(f, None)
    for part in ("rpy   +0.0  +0.0  +40.0 deg sd 0.50/2.00", "ch ok 10/12 [residual dead ch3",
                 "imu 200 Hz offset +0.71 ms", "lag ms acq 7 dec 40 rec 46",
                 "rec sixaxis-x.mcap 2.0 GB free", "gaps 3"):
        assert part in line, (part, line)
    # the next period: lags of what came since only, the IMU rate from the new samples
    g = stats.snapshot(elapsed_s=3.0)
    assert g.lag_acq_ms is None and g.lag_dec_ms is None and g.imu_rate_hz == 0.0


def _full_fields() -> liveline.LineFields:
    return liveline.LineFields(
        elapsed_s=26.7, motion=liveline.Motion(1000, 24.13, 24.31, 365.6, 517.2),
        attitude_deg=(-13.5, 19.0, 15.3), sigma_deg=(1.04, 0.12), channels_ok=12,
        imu_rate_hz=200.0, imu_mode=1, imu_offset_ms=0.71,
        rec_file="sixaxis-20261215T162056Z.mcap", disk_free_gb=66.5, lag_acq_ms=9.0,
        lag_dec_ms=38.0, lag_rec_ms=43.0, raw=20000, decoded=19999, imu=4001, gaps=0)


@pytest.mark.parametrize("width", [60, 80, 120, 200])
def test_narrow_terminals_drop_fields_by_priority_never_wrap(width: int) -> None:
    fields = liveline.fields_text(_full_fields())
    line = liveline.fit(fields, width)
    assert len(line) <= width and "\n" not in line
    kept = [(p, t) for p, t in fields if t in line]
    assert line == liveline.SEP.join(t for _, t in kept)  # whole fields, in display order
    assert kept[0][0] == 0 and "a rms" in line  # the time and |a| always fit
    for p, t in fields:  # a field left out did not fit beside the higher ones kept
        if t not in line:
            higher = [len(u) for q, u in kept if q < p]
            assert sum(higher) + len(liveline.SEP) * len(higher) + len(t) > width, t
    if width >= 80:  # what docs/live-line.md promises at each width
        assert "e rms" in line and "ch ok 12/12" in line
    if width >= 120:
        assert "gaps 0" in line and "imu 200 Hz" in line
    if width >= 200:
        assert "rpy" in line and "lag ms" in line
    full = liveline.fit(fields, None)
    assert len(full) > 200 and all(t in full for _, t in fields)


def test_a_terminal_narrower_than_one_field_cuts_it() -> None:
    assert liveline.fit([(0, "x" * 30)], 10) == "x" * 10


def test_width_from_columns_and_no_limit_on_a_pipe(monkeypatch: pytest.MonkeyPatch,
                                                   tmp_path: object) -> None:
    import io

    monkeypatch.setenv("COLUMNS", "72")
    assert liveline.terminal_width(io.StringIO()) == 72
    monkeypatch.delenv("COLUMNS")
    assert liveline.terminal_width(io.StringIO()) is None  # not a terminal: every field
