"""The simulated motions (the virtual prototype's input)."""

from __future__ import annotations

import numpy as np
import pytest

from decoder import quaternion as quat_ops
from decoder.simulate import SCENARIOS, Motion, MotionStream, Scenario, simulate, simulate_reference


def test_required_scenarios_exist() -> None:
    assert {"paper-table1", "sustained-rotation", "rest"} <= set(SCENARIOS)
    assert all(isinstance(s, Scenario) for s in SCENARIOS.values())


def test_paper_case_amplitudes() -> None:
    m = simulate(SCENARIOS["paper-table1"], 1000.0, 3.0)
    assert len(m) == 3000 and m.t[1] == 1e-3
    assert np.allclose(np.abs(m.acc).max(axis=0), 19.7, rtol=1e-3)
    assert np.allclose(np.linalg.norm(m.eps, axis=1).max(), 517.0, rtol=1e-3)
    # Oscillating: the body rate has (almost) zero mean over whole periods.
    assert np.abs(m.body_rate.mean(axis=0)).max() < 0.1


def test_sustained_rotation_has_a_mean_rate() -> None:
    m = simulate(SCENARIOS["sustained-rotation"], 1000.0, 1.0)
    space = quat_ops.rotate(m.quat, m.body_rate).mean(axis=0)
    assert np.allclose(space, 16.455 * np.array([1.0, -0.5, -0.5]), rtol=1e-3)


@pytest.mark.parametrize("name", ["paper-table1", "sustained-rotation"])
def test_orientation_matches_an_independent_solver(name: str) -> None:
    a = simulate(SCENARIOS[name], 1000.0, 3.0)
    b = simulate_reference(SCENARIOS[name], 1000.0, 3.0)
    sign = np.sign(np.sum(a.quat * b.quat, axis=1, keepdims=True))
    assert np.abs(a.quat - sign * b.quat).max() < 1e-10


def test_orientation_is_consistent_with_the_rates() -> None:
    # Finite-difference q' against 1/2 q * [body_rate, 0] (independent of the solver).
    m = simulate(SCENARIOS["sustained-rotation"], 10000.0, 0.2)
    h = 1e-4
    dq = (m.quat[2:] - m.quat[:-2]) / (2 * h)
    om = np.zeros((len(m) - 2, 4))
    om[:, :3] = m.body_rate[1:-1]
    assert np.abs(dq - 0.5 * quat_ops.multiply(m.quat[1:-1], om)).max() < 1e-3


def test_blocks_concatenate_exactly() -> None:
    sc = SCENARIOS["sustained-rotation"]
    whole = MotionStream(sc, 1000.0).next(2500)
    stream = MotionStream(sc, 1000.0)
    parts = [stream.next(n) for n in (1, 0, 999, 7, 1493)]
    for field in ("t", "acc", "eps", "quat"):
        joined = np.concatenate([getattr(p, field) for p in parts])
        assert np.array_equal(joined, getattr(whole, field)), field
    # body_rate = R^T omega goes through np.einsum, whose vectorised inner loop rounds by
    # the block's length on some CPUs (1 ulp, 3.6e-15 rad/s, seen on an AMD EPYC): equal
    # to rounding, not bit for bit
    joined = np.concatenate([p.body_rate for p in parts])
    np.testing.assert_allclose(joined, whole.body_rate, rtol=0.0, atol=1e-12)
    assert stream.index == 2500


def test_rest_is_still() -> None:
    m = MotionStream(SCENARIOS["rest"], 500.0).next(100)
    assert isinstance(m, Motion)
    assert np.all(m.acc == 0) and np.all(m.eps == 0) and np.all(m.body_rate == 0)
    assert np.allclose(m.quat, [0, 0, 0, 1])


def test_quaternions_stay_unit() -> None:
    m = simulate(SCENARIOS["sustained-rotation"], 1000.0, 10.0)
    assert np.abs(np.linalg.norm(m.quat, axis=1) - 1).max() < 1e-12


def test_bad_rate_raises() -> None:
    with pytest.raises(ValueError, match="rate_hz"):
        MotionStream(SCENARIOS["rest"], 0.0)
    with pytest.raises(ValueError, match="n must"):
        MotionStream(SCENARIOS["rest"], 100.0).next(-1)
