"""bench/bench_tilt_bound.py: the tilt bounds that say whether 0.2 deg is reachable with a
gyro. Each figure is computed two independent ways, and they must agree."""

from __future__ import annotations

import math
from types import ModuleType

import benchmods
import pytest

from decoder.simulate import SCENARIOS


@pytest.fixture(scope="module")
def tb() -> ModuleType:
    return benchmods.load("bench_tilt_bound")


def test_the_frequency_integral_matches_its_closed_form(tb: ModuleType) -> None:
    # gravity condition with white noise N and alpha_b with N_a only: the Wiener
    # smoother's variance is (1/pi) int dw / (A + B w^4) = (A / B)^(1/4) / (2 sqrt(2) A)
    noise = tb.Noise(gyro=1.0, bias_walk=1.0, force=2e-8, alpha=3e-4)
    a = tb.G**2 / noise.force
    b = 1.0 / noise.alpha
    want = math.sqrt((a / b) ** 0.25 / (2.0 * math.sqrt(2.0) * a))
    got = tb.smoother_sigma([], noise, 0.3, 0.0, False)
    assert got == pytest.approx(want, rel=1e-4)


def test_the_smoother_bound_is_what_an_rts_smoother_reaches(tb: ModuleType) -> None:
    """The frequency-domain bound against the Rauch-Tung-Striebel smoother of the state
    model, in the middle of a 300 s record (wave buoy, literal table3 gyro, sway axis),
    and the Riccati steady state against the Kalman recursion at the end."""
    noise = tb.sensor_noise("table3")
    terms = tb.horizontal_terms(SCENARIOS["wave-buoy"], 2)
    fwd, back = tb.rts_sigmas(terms, noise, 0.3, 0.01, 300.0, 0.02)
    mid = back[len(back) // 2]
    assert mid == pytest.approx(tb.smoother_sigma(terms, noise, 0.3, 0.01, True), rel=0.01)
    assert fwd[-1] == pytest.approx(tb.filter_sigma(terms, noise, 0.3, 0.01, 0.02), rel=1e-6)
    assert mid < 0.5 * fwd[-1]  # the future halves it at least, here


def test_the_bounds_order_as_physics_says(tb: ModuleType) -> None:
    """Smoother <= filter; a more predictable motion (less damping) and a stabler gyro
    give a lower bound; the literal table3 gyro cannot hold 0.2 deg on the wave buoy in
    real time under the filter's motion model class (the figure docs/imu.md quotes)."""
    sc = SCENARIOS["wave-buoy"]
    t3 = tb.sensor_noise("table3")
    wt = tb.sensor_noise("wt901")
    for noise in (t3, wt):
        for zeta in (0.1, 0.3):
            assert (tb.tilt_deg(sc, tb.smoother_sigma, noise, zeta, 0.01, True)
                    < tb.tilt_deg(sc, tb.filter_sigma, noise, zeta, 0.01))
    assert (tb.tilt_deg(sc, tb.filter_sigma, t3, 0.1, 0.01)
            < tb.tilt_deg(sc, tb.filter_sigma, t3, 0.3, 0.01))
    assert (tb.tilt_deg(sc, tb.filter_sigma, wt, 0.3, 0.01)
            < 0.1 * tb.tilt_deg(sc, tb.filter_sigma, t3, 0.3, 0.01))
    assert tb.tilt_deg(sc, tb.filter_sigma, t3, 0.3, 0.01) > 1.0
