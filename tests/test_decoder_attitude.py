"""Attitude estimators: body-frame outputs, "fused" vs "integrate" under noise, the IMU
path (bad samples, counters), split invariance, state snapshot, new scenarios."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

import decoder
from decoder import AttitudeConfig, ImuInput, StreamDecoder, error_percent, forward_forces
from decoder import quaternion as quat_ops
from decoder.simulate import SCENARIOS, Motion, simulate
from imu.sim import ImuErrorModel, ImuSimulator

MODEL = decoder.SensorModel(mass=0.5, half_edge=0.021, branch_length=0.024, stiffness=2.07e8)
RATE = 1000.0
NOISE_N = 4e-4  # 0.2 mV RMS through the default 0.5 V/N chain (daq.charge_amp)
GU = np.array([1.0, 0.0, 0.0])


def _case(name: str, seconds: float, noise: float = NOISE_N, seed: int = 1
          ) -> tuple[Motion, np.ndarray]:
    m = simulate(SCENARIOS[name], RATE, seconds)
    f = forward_forces(MODEL, m.acc, m.eps, m.quat)
    if noise:
        f = f + np.random.default_rng(seed).normal(0.0, noise, f.shape)
    return m, f


def _imu(m: Motion, seed: int = 1, mag: bool = True) -> ImuInput:
    sub = Motion(*(getattr(m, k)[::5] for k in ("t", "acc", "eps", "quat", "body_rate")))
    out = ImuSimulator(200.0, ImuErrorModel(), seed=seed).apply(sub)
    return ImuInput(out.t, out.gyro, out.acc, out.mag if mag else None)


def _errors(q: np.ndarray, q_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    e = quat_ops.to_rotvec(quat_ops.multiply(q_true, quat_ops.conjugate(q)))
    yaw = e @ GU
    return np.linalg.norm(e - np.outer(yaw, GU), axis=1), np.abs(yaw)


PAPER3 = _case("paper-table1", 3.0, noise=0.0)


def test_body_frame_outputs_match_truth_noise_free() -> None:
    m, f = PAPER3
    for att in ("integrate", "fused"):
        r = decoder.decode(MODEL, f, RATE, attitude=att)
        sf = quat_ops.rotate_inverse(m.quat, m.acc - MODEL.g)
        eb = quat_ops.rotate_inverse(m.quat, m.eps)
        assert error_percent(r.specific_force, sf) < 1e-9
        assert error_percent(r.eps_body, eb) < 1e-9
        assert r.attitude == att
    paper = decoder.decode(MODEL, f, RATE, method="paper")  # integrate implied
    assert paper.attitude == "integrate"
    assert error_percent(paper.specific_force, sf) < 1e-9


def test_fused_keeps_paper_accuracy_noise_free_and_integrate_unchanged() -> None:
    m, f = PAPER3
    fused = decoder.decode(MODEL, f, RATE)  # default: fused
    assert fused.attitude == "fused"
    assert error_percent(fused.acc, m.acc) <= 0.1
    assert error_percent(fused.eps, m.eps) <= 0.1
    integ = decoder.decode(MODEL, f, RATE, attitude="integrate")
    assert error_percent(integ.acc, m.acc) <= 1e-4
    assert np.all(np.isnan(integ.attitude_sigma))
    assert np.all(np.isfinite(fused.attitude_sigma)) and np.all(fused.attitude_sigma >= 0)


def test_bad_configuration_is_rejected() -> None:
    with pytest.raises(ValueError, match="paper"):
        StreamDecoder(MODEL, RATE, method="paper", attitude="fused")
    with pytest.raises(ValueError, match="attitude"):
        StreamDecoder(MODEL, RATE, attitude="kalman")
    with pytest.raises(ValueError, match="leak_hz"):
        StreamDecoder(MODEL, RATE, attitude="fused", leak_hz=0.1)
    with pytest.raises(ValueError, match="numba"):
        StreamDecoder(MODEL, RATE, attitude="fused", kernel="numpy")
    with pytest.raises(ValueError, match="update_every"):
        AttitudeConfig(update_every=0)
    with pytest.raises(ValueError, match="imu_mount"):
        StreamDecoder(MODEL, RATE, imu_mount=[0, 0, 0, 0])


NOISY60 = _case("paper-table1", 60.0)


def test_fused_tilt_stays_bounded_under_noise_where_integrate_drifts() -> None:
    m, f = NOISY60
    integ = decoder.decode(MODEL, f, RATE, attitude="integrate")
    fused = decoder.decode(MODEL, f, RATE)
    ti, _ = _errors(integ.quat, m.quat)
    tf, _ = _errors(fused.quat, m.quat)
    last = slice(50_000, 60_000)
    assert np.degrees(ti[last]).max() > 20.0  # integrate: tens of degrees after 60 s
    assert np.degrees(np.sqrt(np.mean(tf[last] ** 2))) < 0.7
    assert np.degrees(tf[last]).max() < 1.5
    # ground-frame da on the gravity axis stays at the percent level
    assert error_percent(fused.acc[last, :1], m.acc[last, :1]) < 1.5
    # the reported tilt sigma is of the order of the actual error (not 1000x off)
    sig = fused.attitude_sigma[last, 0]
    rms = math.sqrt(float(np.mean(tf[last] ** 2)))
    assert rms / 5 < float(np.median(sig)) < rms * 5


def test_yaw_sigma_grows_without_imu_and_is_bounded_with_magnetometer() -> None:
    m, f = NOISY60
    free = decoder.decode(MODEL, f, RATE)
    ys = free.attitude_sigma[:, 1]
    assert ys[59_000] > 4 * ys[10_000] and ys[-1] > 0.05  # grows, says so
    imu = _imu(m)
    withmag = decoder.decode(MODEL, f, RATE, imu=imu)
    ym = withmag.attitude_sigma[:, 1]
    assert ym[-1] < 0.02 and ym[-1] < ys[-1] / 10
    _, yaw = _errors(withmag.quat, m.quat)
    assert np.degrees(yaw[50_000:]).max() < 3.0


@pytest.mark.parametrize("imu_kind", ["none", "table3", "wt901"])
def test_attitude_sigma_is_consistent_with_the_actual_error(imu_kind: str) -> None:
    # The reported 1-sigma must say how far off the attitude is: RMS error / RMS sigma
    # within a factor of 2.5 either way, tilt and yaw, over 5-60 s of the noisy paper case
    # (the main job's motion; its gyro saturates the Table-3 IMU, so yaw rests on the
    # magnetometer there). The yaw sigma used to be 6x too small with the magnetometer:
    # its yaw measurement ignored that a tilt error moves the horizontal field too.
    m, f = NOISY60
    imu = cfg = None
    if imu_kind != "none":
        sub = Motion(*(getattr(m, k)[::5] for k in ("t", "acc", "eps", "quat", "body_rate")))
        out = ImuSimulator(200.0, ImuErrorModel.preset(imu_kind), seed=1).apply(sub)
        imu = ImuInput(out.t, out.gyro, out.acc, out.mag)
        cfg = AttitudeConfig.wt901() if imu_kind == "wt901" else AttitudeConfig()
    r = decoder.decode(MODEL, f, RATE, imu=imu, attitude_config=cfg)
    err = _errors(r.quat, m.quat)
    win = slice(5_000, None)
    for k, name in enumerate(("tilt", "yaw")):
        e_rms = math.sqrt(float(np.mean(err[k][win] ** 2)))
        s_rms = math.sqrt(float(np.mean(r.attitude_sigma[win, k] ** 2)))
        assert s_rms / 2.5 < e_rms < 2.5 * s_rms, (name, math.degrees(e_rms),
                                                   math.degrees(s_rms))


def test_fused_does_not_drift_on_noise_free_forces_over_40_s() -> None:
    # On clean forces the integration is exact and the filter must leave it so: its
    # gravity condition (a motion model, never exact) may move the tilt only as far as
    # the process noise allows, and the alpha-bias walk was that allowance (at 1e-5
    # rad/s^2/sqrt(s) the vehicle's da grew to 0.06 % in 40 s). With the Table-3 IMU
    # the magnetometer's own noise (its learnt reference) sets the floor, below 0.1 %.
    for name, bound in (("paper-table1", 0.005), ("vehicle", 0.03)):
        m, f = _case(name, 40.0, noise=0.0)
        r = decoder.decode(MODEL, f, RATE)
        assert error_percent(r.acc, m.acc) <= bound, name
        # the two-band motion model of the stable-gyro presets (measured 0.0045 / 0.017 %)
        r2 = decoder.decode(MODEL, f, RATE, attitude_config=AttitudeConfig.wt901())
        assert error_percent(r2.acc, m.acc) <= 2 * bound, (name, "two bands")
        if name == "paper-table1":
            withimu = decoder.decode(MODEL, f, RATE, imu=_imu(m))
            assert error_percent(withimu.acc, m.acc) <= 0.1


def test_magnetometer_between_force_samples_is_used_at_its_own_time() -> None:
    # The daemon's IMU times fall between force samples (clock offset, jitter): an IMU
    # sample is filtered at the next force sample, up to 1 ms later, when the paper
    # motion has turned by up to 0.9 deg. The field is rotated back to its own time;
    # without that, 0.4 ms off the grid gave yaw 0.88 deg RMS against 0.35 on the grid
    # (sigma 0.47), the main job's overconfident yaw.
    secs = 15.0
    m5 = simulate(SCENARIOS["paper-table1"], 5 * RATE, secs)
    m = Motion(*(getattr(m5, k)[::5] for k in ("t", "acc", "eps", "quat", "body_rate")))
    f = forward_forces(MODEL, m.acc, m.eps, m.quat)
    f = f + np.random.default_rng(1).normal(0.0, NOISE_N, f.shape)
    yaw_rms = []
    for shift in (0, 2):  # IMU samples at k / 200 s, and 0.4 ms later
        sub = Motion(*(getattr(m5, k)[shift::25] for k in ("t", "acc", "eps", "quat",
                                                             "body_rate")))
        out = ImuSimulator(200.0, ImuErrorModel(), seed=1).apply(sub)
        r = decoder.decode(MODEL, f, RATE, imu=ImuInput(out.t, out.gyro, out.acc, out.mag))
        _, yaw = _errors(r.quat, m.quat)
        yaw_rms.append(math.sqrt(float(np.mean(yaw[5_000:] ** 2))))
        sig = math.sqrt(float(np.mean(r.attitude_sigma[5_000:, 1] ** 2)))
        assert yaw_rms[-1] < 1.5 * sig
    assert yaw_rms[1] < 1.2 * yaw_rms[0]


SPLIT = _case("vehicle", 20.0)


def test_fused_is_split_invariant() -> None:
    # Updates happen at fixed global sample indices and IMU samples are used at the
    # force sample that covers them, so any split gives the same arithmetic; only the
    # numba kernel's vectorised passes may round differently: 1e-9 relative is ample.
    m, f = SPLIT
    imu = _imu(m)
    whole = decoder.decode(MODEL, f, RATE, imu=imu)
    t, gyro, mag = imu.arrays()
    for sizes in ([1000] * 20, [1, 7, 333, 4096, 50, 999, 12_000], [17] * 1200):
        dec = StreamDecoder(MODEL, RATE)
        parts, i = [], 0
        for n in [*sizes, len(f)]:
            j = min(i + n, len(f))
            # IMU samples with the block that covers their time (some a block early)
            sel = (t * RATE >= i) & (t * RATE < j + 3)
            sel &= ~(t * RATE < i)  # not already sent
            parts.append(dec.push(f[i:j], imu=ImuInput(t[sel], gyro[sel], gyro[sel] * 0,
                                                      mag[sel])))
            t = np.where(sel, -1.0, t)  # mark as sent
            i = j
            if i >= len(f):
                break
        parts.append(dec.flush())
        got = decoder.DecodeResult.concatenate(parts)
        assert len(got) == len(whole)
        for name in ("quat", "acc", "attitude_sigma"):
            a, b = getattr(got, name), getattr(whole, name)
            assert np.abs(a - b).max() <= 1e-9 * max(1.0, float(np.abs(b).max())), name
        t, gyro, mag = imu.arrays()


def test_bad_imu_samples_are_dropped_counted_and_do_not_poison() -> None:
    m, f = SPLIT
    imu = _imu(m)
    t, gyro, mag = imu.arrays()
    acc = np.asarray(imu.acc)
    clean = StreamDecoder(MODEL, RATE)
    ref = [clean.push(f[i:i + 1000], imu=ImuInput(t[(t * RATE >= i) & (t * RATE < i + 1000)],
                                                  gyro[(t * RATE >= i) & (t * RATE < i + 1000)],
                                                  acc[(t * RATE >= i) & (t * RATE < i + 1000)],
                                                  mag[(t * RATE >= i) & (t * RATE < i + 1000)]))
           for i in range(0, len(f), 1000)]
    dirty = StreamDecoder(MODEL, RATE)
    got = []
    for i in range(0, len(f), 1000):
        sel = (t * RATE >= i) & (t * RATE < i + 1000)
        bt, bg, ba, bm = t[sel], gyro[sel], acc[sel], mag[sel]
        # inserted bad samples: NaN gyro, NaN time, saturated, out of order, late
        extra = [bt[-1] + 1e-4, math.nan, bt[-1] + 2e-4, bt[0], i / RATE - 0.5]
        bt = np.concatenate([bt, extra])
        bg = np.concatenate([bg, [[math.nan, 0, 0], [0, 0, 0], [10.0, 0, 0], [0, 0, 0],
                                  [0, 0, 0]]])
        ba = np.concatenate([ba, np.zeros((5, 3))])
        bm = np.concatenate([bm, np.full((5, 3), math.nan)])
        got.append(dirty.push(f[i:i + 1000], imu=ImuInput(bt, bg, ba, bm)))
    a = decoder.DecodeResult.concatenate(ref)
    b = decoder.DecodeResult.concatenate(got)
    c = dirty.attitude_counters()
    blocks = len(f) // 1000
    assert c["imu_dropped_nonfinite"] == 2 * blocks
    assert c["imu_dropped_saturated"] == blocks
    # the out-of-order copy of the block's first sample and the late one (except in the
    # first block, where t = -0.5 s is merely older than anything: also out of order)
    assert c["imu_dropped_out_of_order"] + c["imu_dropped_late"] == 2 * blocks
    assert c["imu_used"] == clean.attitude_counters()["imu_used"]
    assert c["imu_mag_dropped_nonfinite"] == blocks  # the saturated one's NaN field
    # the saturated sample still has a valid time, so the gyro low-pass model steps once
    # more: tiny differences only, no poisoning
    assert np.all(np.isfinite(b.quat))
    ta, _ = _errors(a.quat, m.quat[:len(a)])
    tb, _ = _errors(b.quat, m.quat[:len(b)])
    assert abs(math.degrees(tb[-5000:].max()) - math.degrees(ta[-5000:].max())) < 0.1


def test_state_snapshot_round_trip() -> None:
    m, f = SPLIT
    imu = _imu(m)
    t, gyro, mag = imu.arrays()
    acc = np.asarray(imu.acc)

    def imu_for(lo: int, hi: int, shift: int = 0) -> ImuInput:
        sel = (t * RATE >= lo) & (t * RATE < hi)
        return ImuInput(t[sel] - shift / RATE, gyro[sel], acc[sel], mag[sel])

    whole = StreamDecoder(MODEL, RATE)
    ref = decoder.DecodeResult.concatenate(
        [whole.push(f[i:i + 1000], imu=imu_for(i, i + 1000)) for i in range(0, len(f), 1000)])
    first = StreamDecoder(MODEL, RATE)
    k = 9000
    out1 = decoder.DecodeResult.concatenate(
        [first.push(f[i:i + 1000], imu=imu_for(i, i + 1000)) for i in range(0, k, 1000)])
    state = json.loads(json.dumps(first.attitude_state()))  # plain JSON
    last = len(out1) - 1  # the new stream's sample 0 stands for this sample
    second = StreamDecoder(MODEL, RATE)
    second.set_state(out1.quat[-1], out1.body_rate[-1], attitude_state=state)
    out2 = decoder.DecodeResult.concatenate(
        [second.push(f[i:i + 1000], imu=imu_for(i, i + 1000, shift=last))
         for i in range(last, len(f), 1000)])
    assert np.allclose(out2.quat[0], out1.quat[-1])
    n = min(len(out2), len(ref) - last)
    tr, _ = _errors(ref.quat[last:last + n], m.quat[last:last + n])
    tc, _ = _errors(out2.quat[:n], m.quat[last:last + n])
    dq = _errors(out2.quat[:n], ref.quat[last:last + n])[0]
    # restarting changes only the Hermite end slope of one interval: the attitude
    # continues to within a small fraction of its own error
    assert np.degrees(dq).max() < 0.05
    assert abs(np.degrees(tc).max() - np.degrees(tr).max()) < 0.05
    assert second.attitude_counters()["imu_used"] >= first.attitude_counters()["imu_used"]
    with pytest.raises(RuntimeError):
        second.set_state(out1.quat[-1], out1.body_rate[-1], attitude_state=state)
    with pytest.raises(ValueError, match="attitude state"):
        StreamDecoder(MODEL, RATE).set_state([0, 0, 0, 1], [0, 0, 0], attitude_state={"x": 1})
    # a snapshot of the one-band filter (version 2, 36 error states) is refused by name
    with pytest.raises(ValueError, match="attitude state version 2 not supported"):
        StreamDecoder(MODEL, RATE).set_state(out1.quat[-1], out1.body_rate[-1],
                                             attitude_state=dict(state, version=2))


@pytest.mark.parametrize("name", ["wave-buoy", "vehicle"])
def test_new_scenarios_stay_within_ranges(name: str) -> None:
    m = simulate(SCENARIOS[name], 100.0, 600.0)
    up = quat_ops.rotate_inverse(m.quat, np.tile([1.0, 0.0, 0.0], (len(m), 1)))
    roll = np.degrees(np.arctan2(up[:, 1], up[:, 0]))
    pitch = np.degrees(np.arctan2(up[:, 2], up[:, 0]))
    assert np.abs(roll).max() <= 15.0 and np.abs(pitch).max() <= 15.0
    assert np.degrees(np.abs(m.body_rate).max()) < 200.0  # under 200 deg/s (< 300: Table 3)
    spec = quat_ops.rotate_inverse(m.quat, m.acc - MODEL.g)
    assert np.abs(spec).max() < 6 * 9.80665  # within +-6 g per axis
    if name == "wave-buoy":
        assert 0.5 < np.ptp(m.acc[:, 0]) / 2 < 6.0  # heave acceleration of a few m of waves
    # bounded motion: the rate has no mean (no drift of the orientation)
    assert np.abs(m.body_rate.mean(axis=0)).max() < 0.01


def test_existing_scenarios_unchanged_by_components() -> None:
    sc = SCENARIOS["paper-table1"]
    assert sc.components == ()
    t = np.linspace(0, 3, 301)
    w = 2 * math.pi * 5.0
    expected = np.array(sc.acc_amplitude) * np.sin(w * t[:, None] + np.array(sc.acc_phase))
    assert np.array_equal(sc.acc(t), expected)
    d = sc.delayed(1.0)
    assert d.ramp_s == pytest.approx(0.2)


def test_magnetometer_in_imu_simulator() -> None:
    m = simulate(SCENARIOS["vehicle"], 200.0, 2.0)
    out = ImuSimulator(200.0, ImuErrorModel.ideal()).apply(m)
    field = np.asarray(ImuErrorModel().mag_field_ut)
    assert np.linalg.norm(field) == pytest.approx(50.0)
    inc = math.degrees(math.asin(field[0] / np.linalg.norm(field)))
    assert inc == pytest.approx(60.0)
    assert np.allclose(quat_ops.rotate(m.quat, out.mag), field, atol=1e-9)
    noisy = ImuSimulator(200.0, ImuErrorModel(), seed=3).apply(m)
    plain = ImuSimulator(200.0, ImuErrorModel(), seed=3)
    assert np.array_equal(noisy.gyro, plain.apply(m).gyro)  # mag noise: its own stream


def test_fused_with_a_masked_channel_keeps_accuracy() -> None:
    m, f = PAPER3
    mask = np.ones(12, dtype=bool)
    mask[4] = False
    dead = f.copy()
    dead[:, 4] = 0.0
    r = decoder.decode(MODEL, dead, RATE, mask=mask)
    assert r.attitude == "fused"
    assert error_percent(r.acc, m.acc) <= 0.1


def test_imu_mount_rotation_is_applied() -> None:
    # The same IMU, mounted rotated by q_m (IMU-frame vectors v_imu = R_m^T v_pedestal):
    # with imu_mount = q_m the result equals the aligned one to rounding.
    m, f = SPLIT
    imu = _imu(m)
    t, gyro, mag = imu.arrays()
    q_m = quat_ops.from_rotvec(np.array([0.3, -0.5, 0.9]))
    rot = quat_ops.to_matrix(q_m)
    turned = ImuInput(t, gyro @ rot, np.asarray(imu.acc) @ rot, mag @ rot)  # R^T v per row
    a = decoder.decode(MODEL, f, RATE, imu=imu)
    b = decoder.decode(MODEL, f, RATE, imu=turned, imu_mount=q_m)
    assert np.abs(a.quat - b.quat).max() < 1e-9
    c = decoder.decode(MODEL, f, RATE, imu=turned)  # mount ignored: the gyro disagrees
    assert np.abs(a.quat - c.quat).max() > 1e-4


def test_wt901_error_preset_values_and_table3_default() -> None:
    wt = ImuErrorModel.wt901()
    # datasheet figures (imu.sim docstring): ranges, LSBs, turn-on bounds, noise
    assert (wt.gyro_range_dps, wt.acc_range_g) == (2000.0, 16.0)
    assert wt.gyro_resolution_dps == pytest.approx(2000.0 / 32768.0)
    assert wt.acc_resolution_g == pytest.approx(16.0 / 32768.0)
    assert (wt.gyro_zero_error_dps, wt.acc_bias_g) == (5.0, 0.06)
    assert wt.gyro_noise_dps == pytest.approx(0.01 * math.sqrt(100.0))  # density at 200 Hz
    assert wt.acc_noise_g == pytest.approx(300e-6 * math.sqrt(100.0))
    assert wt.bandwidth_hz == 20.0 and wt.mag_resolution_ut == 0.15
    # bias random walk 3e-4 deg/s per sqrt(s): 300x below the Table-3 reading
    walk = wt.gyro_instability_dps / math.sqrt(wt.gyro_instability_horizon_s)
    assert walk == pytest.approx(3e-4)
    t3 = ImuErrorModel.table3()
    assert t3 == ImuErrorModel() == ImuErrorModel.preset("table3")
    assert t3.gyro_instability_dps / math.sqrt(t3.gyro_instability_horizon_s) \
        == pytest.approx(0.1)
    assert ImuErrorModel.preset("wt901") == wt
    with pytest.raises(KeyError, match="wt901"):
        ImuErrorModel.preset("mpu6050")
    cfg = AttitudeConfig.wt901()
    assert (cfg.gyro_range_dps, cfg.gyro_bias_dps, cfg.gyro_bias_walk_dps) == (2000.0, 5.0, 3e-4)
    assert AttitudeConfig.wt901(update_every=10).update_every == 10


def test_wt901_simulator_output_is_quantised_and_table3_output_unchanged() -> None:
    m = simulate(SCENARIOS["vehicle"], 200.0, 2.0)
    wt = ImuSimulator(200.0, ImuErrorModel.wt901(), seed=3).apply(m)
    lsb = 2000.0 / 32768.0 * math.pi / 180.0
    assert np.allclose(wt.gyro / lsb, np.round(wt.gyro / lsb), atol=1e-6)
    assert np.allclose(wt.mag / 0.15, np.round(wt.mag / 0.15), atol=1e-6)
    # the Table-3 model's gyro/acc stream does not depend on the magnetometer fields
    a = ImuSimulator(200.0, ImuErrorModel(), seed=3).apply(m)
    b = ImuSimulator(200.0, ImuErrorModel.table3(), seed=3).apply(m)
    assert np.array_equal(a.gyro, b.gyro) and np.array_equal(a.mag, b.mag)


def test_fused_with_wt901_imu_keeps_tilt_small_and_sigma_consistent() -> None:
    # 60 s: the first ~30 s are a start transient (the +-5 deg/s turn-on gyro bias is
    # learnt against a decoded rate that random-walks; up to 1.5 deg tilt, docs/decoder.md)
    m, f = _case("wave-buoy", 60.0)
    sub = Motion(*(getattr(m, k)[::5] for k in ("t", "acc", "eps", "quat", "body_rate")))
    out = ImuSimulator(200.0, ImuErrorModel.wt901(), seed=1).apply(sub)
    imu = ImuInput(out.t, out.gyro, out.acc, out.mag)
    r = decoder.decode(MODEL, f, RATE, imu=imu, attitude_config=AttitudeConfig.wt901())
    tilt, yaw = _errors(r.quat, m.quat)
    late = slice(40_000, None)
    tilt_rms = math.sqrt(float(np.mean(tilt[late] ** 2)))
    sig_rms = math.sqrt(float(np.mean(r.attitude_sigma[late, 0] ** 2)))
    assert tilt_rms < math.radians(0.2)  # the target (600 s in the bench)
    assert float(np.max(yaw[late])) < math.radians(1.0)
    # the filter's own sigma is honest to within a factor of 3 either way
    assert sig_rms / 3 < tilt_rms < 3 * sig_rms


def test_fused_with_wt901_config_is_split_invariant() -> None:
    # the WT901 preset takes other kernel paths (motion time from displacement)
    m, f = SPLIT[0], SPLIT[1][:8000]
    sub = Motion(*(getattr(m, k)[:8000:5] for k in ("t", "acc", "eps", "quat", "body_rate")))
    out = ImuSimulator(200.0, ImuErrorModel.wt901(), seed=2).apply(sub)
    cfg = AttitudeConfig.wt901()
    whole = decoder.decode(MODEL, f, RATE, imu=ImuInput(out.t, out.gyro, out.acc, out.mag),
                           attitude_config=cfg)
    dec = StreamDecoder(MODEL, RATE, attitude_config=cfg)
    parts = []
    for i in range(0, len(f), 777):
        sel = (out.t * RATE >= i) & (out.t * RATE < i + 777)
        parts.append(dec.push(f[i:i + 777], imu=ImuInput(out.t[sel], out.gyro[sel],
                                                          out.acc[sel], out.mag[sel])))
    parts.append(dec.flush())
    got = decoder.DecodeResult.concatenate(parts)
    for name in ("quat", "acc", "attitude_sigma"):
        a, b = getattr(got, name), getattr(whole, name)
        assert np.abs(a - b).max() <= 1e-9 * max(1.0, float(np.abs(b).max())), name
    snap = json.loads(json.dumps(dec.attitude_state()))  # JSON-clean with this config
    assert snap["config"]["motion_time_from_displacement"] is True
    assert snap["config"]["motion_bands"] == 2
    # the two-band state continues through a snapshot as the one-band one does
    k = 4000
    first = StreamDecoder(MODEL, RATE, attitude_config=cfg)
    sel = out.t * RATE < k
    out1 = first.push(f[:k], imu=ImuInput(out.t[sel], out.gyro[sel], out.acc[sel], out.mag[sel]))
    last = len(out1) - 1
    second = StreamDecoder(MODEL, RATE, attitude_config=cfg)
    second.set_state(out1.quat[-1], out1.body_rate[-1],
                     attitude_state=json.loads(json.dumps(first.attitude_state())))
    sel = out.t * RATE >= k
    out2 = second.push(f[last:], imu=ImuInput(out.t[sel] - last / RATE, out.gyro[sel],
                                               out.acc[sel], out.mag[sel]))
    n = len(out2)
    dq = _errors(out2.quat[:n], whole.quat[last:last + n])[0]
    assert np.degrees(dq).max() < 0.05


def _allan(x: np.ndarray, n: int) -> float:
    k = len(x) // n
    means = x[:k * n].reshape(k, n, -1).mean(axis=1)
    return math.sqrt(0.5 * float(np.mean(np.diff(means, axis=0) ** 2)))


def test_table3_dph_bias_is_a_bounded_gauss_markov_with_its_allan_floor() -> None:
    from imu.sim import GM_ALLAN_PEAK, SimImuSource

    model = ImuErrorModel.table3_dph()
    assert model.gyro_instability_model == "gauss-markov"
    rate = 10.0  # the bias process alone (the simulator's 20 Hz low-pass needs > 40 Hz)
    sim = ImuSimulator(rate, replace(model, bandwidth_hz=math.inf), seed=5)
    b = np.concatenate([sim._bias_walk(50_000) for _ in range(4)])  # 20,000 s, deg/s
    # its Allan deviation peaks at the table's 6 deg/h, at 1.89 correlation times
    peak = _allan(b, round(1.89 * model.gyro_instability_corr_s * rate)) * 3600.0
    assert 5.0 < peak < 7.0, peak
    # bounded: the std stays at B / 0.618 (a random walk would grow without end)
    sd = float(b[len(b) // 2:].std()) * 3600.0
    assert 0.75 * 6.0 / GM_ALLAN_PEAK < sd < 1.25 * 6.0 / GM_ALLAN_PEAK, sd
    # the filter's random-walk equivalent: std * sqrt(2 / corr)
    assert math.isclose(model.gyro_bias_walk_dps(),
                        6.0 / 3600.0 / GM_ALLAN_PEAK * math.sqrt(2.0 / 100.0))
    assert math.isclose(ImuErrorModel.table3().gyro_bias_walk_dps(), 0.1)
    # the sim URL knows the preset; a bad process name is refused
    src = SimImuSource("sim://imu-rest?model=table3-dph&realtime=false&rate=100")
    assert src.model == ImuErrorModel.table3_dph()
    with pytest.raises(ValueError, match="gyro_instability_model"):
        ImuErrorModel(gyro_instability_model="flicker")


def test_the_filter_is_tuned_from_the_imu_model_the_config_names() -> None:
    """decoder.imu_model -> AttitudeConfig.for_imu: the filter is told the bias growth of
    the IMU error model of the same name (imu.sim), and an unknown name is refused."""
    from config.daemon import from_dict

    dph = AttitudeConfig.for_imu("table3-dph")
    sim = ImuErrorModel.table3_dph().gyro_bias_walk_dps()
    assert abs(dph.gyro_bias_walk_dps - sim) < 1e-3 * sim
    assert AttitudeConfig.for_imu("wt901").gyro_range_dps == 2000.0
    assert AttitudeConfig.for_imu("table3") == AttitudeConfig()
    assert AttitudeConfig.for_imu("table3", gyro_range_dps=500.0).gyro_range_dps == 500.0
    with pytest.raises(ValueError, match="unknown IMU model 'bno055'"):
        AttitudeConfig.for_imu("bno055")
    assert from_dict({"decoder": {"imu_model": "table3-dph"}}).decoder.imu_model == "table3-dph"


def test_two_motion_bands_are_the_stable_gyro_presets_and_validated() -> None:
    # the wave buoy's 1 % target on its horizontal axes needs the slow and the fast
    # band (600 s, BENCHMARKS.md); the default (Table-3 IMU, no IMU) keeps one band
    assert AttitudeConfig().motion_bands == 1
    for cfg in (AttitudeConfig.wt901(), AttitudeConfig.table3_dph()):
        assert cfg.motion_bands == 2 and cfg.motion_damping == 0.3
    assert AttitudeConfig.wt901(motion_bands=1).motion_bands == 1
    with pytest.raises(ValueError, match="motion_bands"):
        AttitudeConfig(motion_bands=3)
    # two bands on the one-frequency paper motion with the WT901 (5 Hz: above what the
    # split at the 20 Hz update rate resolves; the slow band fades out) keep its tilt
    m, f = NOISY60
    sub = Motion(*(getattr(m, k)[::5] for k in ("t", "acc", "eps", "quat", "body_rate")))
    out = ImuSimulator(200.0, ImuErrorModel.wt901(), seed=1).apply(sub)
    imu = ImuInput(out.t, out.gyro, out.acc, out.mag)
    late = slice(40_000, None)
    tilt = []
    for bands in (1, 2):
        r = decoder.decode(MODEL, f, RATE, imu=imu,
                           attitude_config=AttitudeConfig.wt901(motion_bands=bands))
        tilt.append(math.sqrt(float(np.mean(_errors(r.quat, m.quat)[0][late] ** 2))))
    assert tilt[1] < 1.3 * tilt[0], np.degrees(tilt)


def test_start_up_inflation_widens_the_early_sigma_and_fades() -> None:
    # warm_time_s: while the motion model is unlearnt, the gravity condition's noise is
    # inflated (the tilt sigma is larger at the start), and from warm_time_s on the
    # filter is the usual one again (the sigma returns toward the default's)
    f = SPLIT[1]
    base = decoder.decode(MODEL, f, RATE)
    warm = decoder.decode(MODEL, f, RATE,
                          attitude_config=AttitudeConfig(warm_time_s=15.0, warm_gain=1000.0))

    def ratio(lo: int, hi: int) -> float:
        sl = slice(lo * 1000, hi * 1000)
        return float(np.median(warm.attitude_sigma[sl, 0]) / np.median(base.attitude_sigma[sl, 0]))

    early, end = ratio(8, 12), ratio(18, 20)
    assert early > 1.8, early  # measured 2.2
    assert end < 0.75 * early, (early, end)  # measured 1.36: fading back
