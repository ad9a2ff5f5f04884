"""sim:// source and the charge-amplifier model."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from config.calibration import Calibration, ChannelCalibration, default_calibration
from config.urls import SourceURLError
from daq import open_source
from daq.charge_amp import ChargeAmpChain, ChargeAmpParams
from daq.sim import SimForceSource
from wire.messages import ForceBlock

pytest.importorskip("decoder.simulate")


def blocks(url: str, n: int, **ctx: object) -> tuple[SimForceSource, list[ForceBlock]]:
    src = open_source(url, **ctx)
    assert isinstance(src, SimForceSource)
    out = []
    with src:
        for _ in range(n):
            b = src.read(timeout=2.0)
            assert isinstance(b, ForceBlock)
            out.append(b)
    return src, out


def test_dc_sim_volts_decode_to_true_forces() -> None:
    src, bs = blocks("sim://paper-table1?realtime=false&ac=false&noise=0", 5)
    b = bs[-1]
    assert src.truth is not None and src.truth.first_sample == b.header.first_sample == 400
    assert b.volts.shape == (100, 12) and b.saturated.shape == (100, 12)
    np.testing.assert_allclose(b.newtons(), src.truth.forces, rtol=1e-12, atol=1e-12)
    assert np.abs(src.truth.forces).max() > 1.0  # forces are really there
    # the true motion is the scenario's: the acceleration amplitude of paper-table1
    assert np.abs(src.truth.acc).max() == pytest.approx(19.7, rel=0.05)
    np.testing.assert_allclose(src.truth.t, (400 + np.arange(100)) / 1000.0)
    idx = [x.header.first_sample for x in bs]
    assert idx == [0, 100, 200, 300, 400]
    dt = np.diff([x.header.mono_ns for x in bs])
    np.testing.assert_array_equal(dt, 100_000_000)


def test_ac_coupling_removes_the_static_force() -> None:
    # at rest the branches carry gravity (constant): DC sees it, AC sees nothing
    _, dc = blocks("sim://rest?realtime=false&ac=false&noise=0", 2)
    _, ac = blocks("sim://rest?realtime=false&tau=0.5&noise=0", 2)
    assert np.abs(dc[1].newtons()).max() > 0.1
    assert np.abs(ac[1].volts).max() < 1e-9


def test_ac_step_response_matches_first_order_highpass() -> None:
    rate, tau = 1000.0, 0.2
    chain = ChargeAmpChain(rate, default_calibration(), tau_s=tau)
    f = np.zeros((1000, 12))
    f[100:] = 4.0  # a 4 N step at t = 0.1 s
    v = np.concatenate([chain.process(f[:333]), chain.process(f[333:])])  # across blocks
    v_per_n = ChargeAmpParams().v_per_n
    t = (np.arange(1000) - 100) / rate
    expected = np.where(t >= 0, 4.0 * v_per_n * np.exp(-np.maximum(t, 0) / tau), 0.0)
    np.testing.assert_allclose(v[:, 5], expected, rtol=1e-9, atol=1e-12)
    assert v[100, 0] == pytest.approx(4.0 * v_per_n)  # the step passes at once
    assert v[300, 0] == pytest.approx(4.0 * v_per_n * math.exp(-1.0), rel=1e-9)


def test_block_size_does_not_change_the_signal() -> None:
    _, a = blocks("sim://sustained-rotation?realtime=false&tau=2&noise=0&block_ms=100", 3)
    _, b = blocks("sim://sustained-rotation?realtime=false&tau=2&noise=0&block_ms=30", 10)
    va = np.concatenate([x.volts for x in a])
    vb = np.concatenate([x.volts for x in b])[:300]
    np.testing.assert_allclose(va, vb, rtol=1e-12, atol=1e-13)


def test_noise_seed_and_dead_channel() -> None:
    url = "sim://paper-table1?realtime=false&ac=false&noise=0.01&seed=5&dead=3,7"
    _, a = blocks(url, 3)
    _, b = blocks(url, 3)
    _, c = blocks(url.replace("seed=5", "seed=6"), 3)
    _, clean = blocks("sim://paper-table1?realtime=false&ac=false&noise=0", 3)
    np.testing.assert_array_equal(a[2].volts, b[2].volts)
    assert not np.array_equal(a[2].volts, c[2].volts)
    resid = np.concatenate([x.volts for x in a]) - np.concatenate([x.volts for x in clean])
    live = [i for i in range(12) if i not in (3, 7)]
    assert np.std(resid[:, live]) == pytest.approx(0.01, rel=0.1)
    dead = np.concatenate([x.volts for x in a])[:, [3, 7]]
    assert np.std(dead) < 0.02 and np.std(np.concatenate([x.volts for x in clean])[:, 3]) > 0.1


def test_saturation_clips_and_flags() -> None:
    cal = Calibration(tuple(ChannelCalibration(f"f{i + 1}", 2.0, 0.0, 0.5) for i in range(12)))
    _, bs = blocks("sim://paper-table1?realtime=false&ac=false&noise=0", 3, calibration=cal)
    v = np.concatenate([b.volts for b in bs])
    sat = np.concatenate([b.saturated for b in bs])
    assert np.abs(v).max() == pytest.approx(0.5)
    assert sat.any() and not sat.all()
    np.testing.assert_array_equal(sat, np.abs(v) >= 0.5 * 0.999)


def test_realtime_paces_to_the_wall_clock() -> None:
    src = open_source("sim://paper-table1?rate=1000&block_ms=50")
    with src:
        assert src.read(timeout=0.001) is None  # the first block is not due yet
        t0 = time.monotonic()
        got = [src.read(timeout=1.0) for _ in range(4)]
        elapsed = time.monotonic() - t0
    assert all(isinstance(b, ForceBlock) for b in got)
    assert 0.15 < elapsed < 1.0


def test_duration_ends_with_eof() -> None:
    src = open_source("sim://rest?realtime=false&duration=0.25")
    with src:
        sizes = [len(src.read(1.0).volts) for _ in range(3)]  # type: ignore[union-attr]
        with pytest.raises(EOFError):
            src.read(1.0)
    assert sizes == [100, 100, 50]


@pytest.mark.parametrize("url, part", [
    ("sim://nowhere", "unknown scenario 'nowhere' (known: paper-table1"),
    ("sim://rest?dead=12", "dead='12'"),
    ("sim://rest?tau=0", "tau=0.0"),
    ("sim://rest?velocity=2", "unknown option 'velocity'"),
])
def test_bad_sim_urls(url: str, part: str) -> None:
    with pytest.raises(SourceURLError, match="form: sim://") as err:
        open_source(url)
    assert part in str(err.value)


@pytest.mark.parametrize("rate, query, samples", [
    (1000.0, "", 100),  # 100 ms up to 100 kHz
    (100000.0, "", 10000),
    (200000.0, "", 10000),  # 50 ms above 100 kHz (the fused decoder's latency target)
    (200000.0, "&block_ms=100", 20000),  # an explicit block_ms wins
    (1000.0, "&block_ms=30", 30),
])
def test_default_block_length_depends_on_the_rate(rate: float, query: str, samples: int) -> None:
    from daq.base import default_block_ms

    src = SimForceSource(f"sim://paper-table1?rate={rate:g}&realtime=false{query}")
    assert src.block == samples
    if not query:
        assert src.block == round(default_block_ms(rate) * 1e-3 * rate)
