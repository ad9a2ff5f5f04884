"""The fused filter's start-up: an honest sigma while the motion model is young."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import decoder
from decoder import AttitudeConfig, ImuInput, StreamDecoder, forward_forces
from decoder import quaternion as quat_ops
from decoder.simulate import SCENARIOS, Motion, simulate
from imu.sim import ImuErrorModel, ImuSimulator

MODEL = decoder.SensorModel(mass=0.5, half_edge=0.021, branch_length=0.024, stiffness=2.07e8)
RATE = 1000.0
NOISE_N = 4e-4  # 0.2 mV RMS through the default 0.5 V/N chain (daq.charge_amp)
GU = np.array([1.0, 0.0, 0.0])


def _buoy(seconds: float, seed: int) -> tuple[Motion, np.ndarray, ImuInput]:
    """The wave buoy with 0.2 mV of force noise and a WT901 whose turn-on gyro bias is
    drawn within +-5 deg/s (seed 1: 0.1, 4.5, -3.6 deg/s)."""
    m = simulate(SCENARIOS["wave-buoy"], RATE, seconds)
    f = forward_forces(MODEL, m.acc, m.eps, m.quat)
    f = f + np.random.default_rng(seed).normal(0.0, NOISE_N, f.shape)
    sub = Motion(*(getattr(m, k)[::5] for k in ("t", "acc", "eps", "quat", "body_rate")))
    out = ImuSimulator(200.0, ImuErrorModel.wt901(), seed=seed).apply(sub)
    return m, f, ImuInput(out.t, out.gyro, out.acc, out.mag)


def _tilt(q: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    e = quat_ops.to_rotvec(quat_ops.multiply(q_true, quat_ops.conjugate(q)))
    return np.asarray(np.linalg.norm(e - np.outer(e @ GU, GU), axis=1))


def _rms(x: np.ndarray) -> float:
    return math.sqrt(float(np.mean(np.square(x))))


BUOY = _buoy(60.0, seed=1)


def test_start_up_sigma_is_honest_while_the_turn_on_bias_is_learnt() -> None:
    # The WT901's turn-on bias is pinned by the gravity condition once its motion model has
    # seen some motion; until then that condition's misfit is not white noise, and the
    # filter's own covariance said 0.12 deg over 15-60 s against 0.37 deg of tilt error
    # (3x). The preset carries that misfit in the reported covariance only: the tilt
    # error must be within 2 sigma there and over the whole start (measured 1.8 / 1.0).
    m, f, imu = BUOY
    r = decoder.decode(MODEL, f, RATE, imu=imu, attitude_config=AttitudeConfig.wt901())
    tilt, sig = _tilt(r.quat, m.quat), r.attitude_sigma[:, 0]
    for lo, hi in ((15, 60), (0, 60)):
        sl = slice(lo * 1000, hi * 1000)
        ratio = _rms(tilt[sl]) / _rms(sig[sl])
        assert 0.5 < ratio < 2.0, (lo, hi, ratio, math.degrees(_rms(tilt[sl])))
    # without the misfit (the filter's own P) the same estimate was 3x optimistic
    own = decoder.decode(MODEL, f, RATE, imu=imu,
                         attitude_config=AttitudeConfig.wt901(warm_time_s=0.0))
    sl = slice(15_000, 60_000)
    assert _rms(tilt[sl]) / _rms(own.attitude_sigma[sl, 0]) > 2.5
    # ... and it is the same estimate: the gains (hence the bias learning) are unchanged
    assert np.array_equal(r.quat, own.quat) and np.array_equal(r.acc, own.acc)
    # the reported excess fades once the model is learnt: the late sigma is P's again
    late = slice(55_000, 60_000)
    assert _rms(r.attitude_sigma[late, 0]) < 1.25 * _rms(own.attitude_sigma[late, 0])


def test_gyro_used_from_a_fresh_streams_first_sample_shrinks_the_transient() -> None:
    # At a fresh stream's start the sensor is at rest (the convention), so the IMU's
    # low-pass model starts exact and the gyro is used at once, not after 20 samples: the
    # turn-on bias is read against a decoded rate 0.1 s younger (it random-walks 0.2
    # deg/s per sqrt(s)), which is what the tilt integrates until the gravity condition
    # pins it (measured over the first 10 s: peak 0.51 against 1.07 deg; 0-15 s RMS 0.50
    # against 0.74)
    m, f, imu = BUOY
    peak, early = [], []
    for settle in (0, 20):
        cfg = AttitudeConfig.wt901(gyro_settle_start_samples=settle)
        tilt = _tilt(decoder.decode(MODEL, f, RATE, imu=imu, attitude_config=cfg).quat, m.quat)
        peak.append(float(tilt[:10_000].max()))
        early.append(_rms(tilt[:15_000]))
    assert AttitudeConfig.wt901().gyro_settle_start_samples == 0
    assert peak[0] < 0.8 * peak[1], np.degrees(peak)
    assert early[0] < 0.8 * early[1], np.degrees(early)
    assert AttitudeConfig().gyro_settle_start_samples is None  # the default: unchanged
    with pytest.raises(ValueError, match="gyro_settle_start_samples"):
        AttitudeConfig(gyro_settle_start_samples=-1)
    # the presets' motion variances at their upper bound (the buoy's z0 margin, 600 s in
    # the bench); the default takes them as learnt
    assert AttitudeConfig().variance_margin == 0.0
    assert AttitudeConfig.wt901().variance_margin == AttitudeConfig.table3_dph().variance_margin
    with pytest.raises(ValueError, match="variance_margin"):
        AttitudeConfig(variance_margin=-1.0)


def test_start_up_sigma_only_mode_is_validated_and_snapshotted() -> None:
    # the excess is part of the snapshot (state version 4): a stream resumed during the
    # start-up continues its sigma; older versions are refused by name
    _, f, imu = BUOY
    cfg = AttitudeConfig.wt901()
    assert cfg.warm_sigma_only and cfg.warm_time_s > 0
    assert AttitudeConfig().warm_time_s == 0.0  # the default filter is unchanged
    k = 20_000
    t = np.asarray(imu.t_s)
    g, a, mg = (np.asarray(x) for x in (imu.gyro, imu.acc, imu.mag))
    whole = decoder.decode(MODEL, f[:30_000], RATE, imu=ImuInput(t[:6000], g[:6000], a[:6000],
                                                                   mg[:6000]),
                           attitude_config=cfg)
    first = StreamDecoder(MODEL, RATE, attitude_config=cfg)
    sel = t * RATE < k
    out1 = first.push(f[:k], imu=ImuInput(t[sel], g[sel], a[sel], mg[sel]))
    state = json.loads(json.dumps(first.attitude_state()))
    assert state["version"] == 4
    last = len(out1) - 1
    second = StreamDecoder(MODEL, RATE, attitude_config=cfg)
    second.set_state(out1.quat[-1], out1.body_rate[-1], attitude_state=state)
    sel = (t * RATE >= k) & (t * RATE < 30_000)
    out2 = second.push(f[last:30_000], imu=ImuInput(t[sel] - last / RATE, g[sel], a[sel],
                                                     mg[sel]))
    n = len(out2)
    ref = whole.attitude_sigma[last:last + n, 0]
    assert np.abs(out2.attitude_sigma[:n, 0] - ref).max() < 0.05 * ref.max()
    with pytest.raises(ValueError, match="attitude state version 3 not supported"):
        StreamDecoder(MODEL, RATE, attitude_config=cfg).set_state(
            out1.quat[-1], out1.body_rate[-1], attitude_state=dict(state, version=3))


# The four bench presets (bench/bench_decode.py --fused): label -> (AttitudeConfig.for_imu
# name, simulated IMU model or None)
PRESETS = {
    "default-noimu": ("table3", None),
    "default-table3": ("table3", "table3"),
    "wt901": ("wt901", "wt901"),
    "table3-dph": ("table3-dph", "table3-dph"),
}
# Sums of the tilt error (rad), |acc - truth|, |eps - truth| and of the tilt sigma over
# 10 s of paper-table1 with 0.4 mN of force noise in blocks of 1000, per preset. The
# restructured covariance work in decoder.fused_kernel gave the estimate of 32a4a7f bit
# for bit on the machine that made it (BENCHMARKS.md: compared array by array); these
# figures hold it to 1e-11 relative: a 1e-4 relative change of one noise setting moves
# them by 5e-11 to 4e-8, while a CPU whose numpy, BLAS or libm round the simulated inputs
# differently by an ulp does not fail it (hashes of the outputs would: einsum rounds by
# block length on some CPUs).
ESTIMATE_SUMS = {
    "default-noimu": (106.27707284240296, 5443.246508726937, 79565.3631504533,
        114.98058719557099),
    "default-table3": (85.76410570070641, 3581.597017875085, 48643.52930206887,
        102.90251556522867),
    "wt901": (169.964459736597, 6719.276780850358, 80286.29789202791,
        232.8774156232571),
    "table3-dph": (147.7723328710242, 5200.317733327364, 66715.99085298323,
        167.66797327915054),
}


def preset_runs() -> dict[str, tuple[float, float, float, float]]:
    """The ESTIMATE_SUMS figures of the code as it is."""
    import itertools

    from config.presets import load_model
    from decoder.metrics import attitude_error

    model = load_model("paper-sim")
    motion = simulate(SCENARIOS["paper-table1"], RATE, 10.0)
    forces = forward_forces(model, motion.acc, motion.eps, motion.quat)
    forces = forces + np.random.default_rng(1).normal(0.0, 4e-4, forces.shape)
    imu_motion = simulate(SCENARIOS["paper-table1"], 200.0, 10.0)
    n, block = forces.shape[0], 1000
    out: dict[str, tuple[float, float, float, float]] = {}
    for label, (preset, kind) in PRESETS.items():
        parts: list[ImuInput | None] = [None] * (n // block)
        if kind is not None:
            o = ImuSimulator(200.0, ImuErrorModel.preset(kind), seed=1).apply(imu_motion)
            edges = np.searchsorted(o.t * RATE, np.arange(0, n + block, block) - 0.5)
            cuts = list(itertools.pairwise(edges.tolist()))[:n // block]
            parts = [ImuInput(o.t[a:b], o.gyro[a:b], o.acc[a:b], o.mag[a:b]) for a, b in cuts]
        dec = StreamDecoder(model, RATE, attitude_config=AttitudeConfig.for_imu(preset))
        outs = [dec.push(forces[i:i + block], imu=parts[c])
                for c, i in enumerate(range(0, n, block))]
        outs.append(dec.flush())
        got = {k: np.concatenate([getattr(r, k) for r in outs if len(r)])
               for k in ("quat", "acc", "eps", "attitude_sigma")}
        m = len(got["quat"])
        # the errors against the truth, not the outputs: they are ~1 % of the signal, so
        # a change of the filter moves them ~100x more in relative terms
        tilt, _ = attitude_error(got["quat"], motion.quat[:m], model.g)
        out[label] = (float(tilt.sum()), float(np.abs(got["acc"] - motion.acc[:m]).sum()),
                      float(np.abs(got["eps"] - motion.eps[:m]).sum()),
                      float(got["attitude_sigma"][:, 0].sum()))
    return out


def test_the_estimate_is_that_of_before_the_kernel_was_restructured() -> None:
    got = preset_runs()
    for label, want in ESTIMATE_SUMS.items():
        assert got[label] == pytest.approx(want, rel=1e-11), label
