"""Streaming decoder: block-split invariance, look-ahead, non-finite input, drift control."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from streaming import streamed

from decoder import (
    FLAG_END,
    FLAG_NONFINITE,
    DecodeResult,
    SensorModel,
    StreamDecoder,
    decode,
    error_percent,
    forward_forces,
    tare,
)
from decoder.metrics import relative_difference
from decoder.simulate import SCENARIOS, MotionStream, simulate

MODEL = SensorModel(mass=0.5, half_edge=0.021, branch_length=0.024, stiffness=2.07e8)
FIELDS = ("acc", "eps", "quat", "body_rate", "residuals")


def _forces(name: str, seconds: float, rate: float = 1000.0) -> np.ndarray:
    m = simulate(SCENARIOS[name], rate, seconds)
    return forward_forces(MODEL, m.acc, m.eps, m.quat)


SHORT = _forces("sustained-rotation", 3.0)


def _streamed(forces: np.ndarray, sizes: list[int], **kw: object) -> DecodeResult:
    kw.setdefault("attitude", "integrate")  # these tests are about the integrator
    return streamed(MODEL, forces, sizes, **kw)


def _assert_same(a: DecodeResult, b: DecodeResult, tol: float = 1e-12,
                 ignore_flags: int = 0) -> None:
    assert len(a) == len(b)
    for name in FIELDS[:-1]:
        assert relative_difference(getattr(a, name), getattr(b, name)) <= tol, name
    # Residuals are dimensionless (units of the weight) and ~1e-16 here: absolute.
    assert np.abs(a.residuals - b.residuals).max() <= tol
    keep = np.uint32(~ignore_flags & 0xFFFFFFFF)
    assert np.array_equal(a.flags & keep, b.flags & keep)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.integers(min_value=1, max_value=700), min_size=1, max_size=12),
       st.sampled_from(["magnus4", "paper"]))
def test_any_block_split_gives_the_one_shot_result(sizes: list[int], method: str) -> None:
    forces = SHORT if method == "magnus4" else _PAPER_STABLE
    whole = decode(MODEL, forces, 1000.0, method=method, attitude="integrate")
    _assert_same(_streamed(forces, sizes, method=method), whole)


# The paper's method diverges under sustained rotation (then tiny rounding differences
# are amplified without bound); its split invariance is tested where it is stable.
_PAPER_STABLE = _forces("paper-table1", 3.0)


def test_large_and_single_sample_blocks() -> None:
    sc = SCENARIOS["sustained-rotation"]
    stream = MotionStream(sc, 1000.0)
    m = stream.next(201_000)
    forces = forward_forces(MODEL, m.acc, m.eps, m.quat)
    whole = decode(MODEL, forces, 1000.0, attitude="integrate")
    _assert_same(_streamed(forces, [100_000, 1, 1, 1, 99_997, 2]), whole)
    assert error_percent(whole.acc, m.acc) < 0.01  # 201 s of sustained rotation
    # Renormalised at fixed sample indices (crossed inside the blocks above): unit.
    assert np.abs(np.linalg.norm(whole.quat, axis=1) - 1.0).max() < 1e-13


def test_lookahead_contract() -> None:
    dec = StreamDecoder(MODEL, 1000.0, attitude="integrate")
    assert dec.lookahead == 1
    assert len(dec.push(SHORT[:1])) == 0  # sample 0 waits for sample 1
    out = dec.push(SHORT[1:10])
    assert (out.start, len(out)) == (0, 9)
    assert len(dec.push(SHORT[:0])) == 0
    last = dec.flush()
    assert (last.start, len(last)) == (9, 1)
    assert last.flags[0] & FLAG_END
    assert len(dec.flush()) == 0
    with pytest.raises(RuntimeError, match="flush"):
        dec.push(SHORT[:1])
    paper = StreamDecoder(MODEL, 1000.0, method="paper", attitude="integrate")
    assert paper.lookahead == 0 and len(paper.push(SHORT[:7])) == 7
    assert len(paper.flush()) == 0


def test_tiny_streams() -> None:
    empty = decode(MODEL, SHORT[:0], 1000.0, attitude="integrate")
    assert len(empty) == 0 and empty.quat.shape == (0, 4) and empty.flags.shape == (0,)
    for n in (1, 2, 3):
        res = decode(MODEL, SHORT[:n], 1000.0, attitude="integrate")
        assert len(res) == n and np.all(np.isfinite(res.acc))
        assert np.allclose(res.quat[0], [0, 0, 0, 1])


def test_nan_sample_is_held_and_flagged_not_poisoning() -> None:
    bad = SHORT.copy()
    bad[500, 3] = np.nan
    bad[501, 0] = np.inf
    bad[0, 5] = np.nan  # before any valid sample: the model's rest forces are used
    res = _streamed(bad, [250, 250, 1, 999])
    assert np.all(np.isfinite(res.acc)) and np.all(np.isfinite(res.quat))
    assert np.flatnonzero(res.flags & FLAG_NONFINITE).tolist() == [0, 500, 501]
    held = SHORT.copy()
    held[0] = MODEL.rest_forces()
    held[500] = held[501] = SHORT[499]
    _assert_same(res, decode(MODEL, held, 1000.0, attitude="integrate"), tol=1e-12,
                 ignore_flags=FLAG_NONFINITE)
    # One-shot API: raises and names the sample and channel.
    one = SHORT.copy()
    one[500, 3] = np.nan
    with pytest.raises(ValueError, match=r"nan.*sample 500, channel 4"):
        decode(MODEL, one, 1000.0, attitude="integrate")


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"rate": 0.0}, "rate"),
        ({"rate": -5.0}, "rate"),
        ({"rate": math.nan}, "rate"),
        ({"method": "rk4"}, "method"),
        ({"mask": [True] * 11}, "mask"),
        ({"mask": [True] * 5 + [False] * 7}, "mask"),
        ({"tare": np.zeros(11)}, "tare"),
        ({"tare": np.full(12, np.nan)}, "tare"),
        ({"leak_hz": -1.0}, "leak_hz"),
        ({"leak_hz": 0.1, "method": "paper"}, "leak_hz"),
        ({"nonfinite": "ignore"}, "nonfinite"),
    ],
)
def test_bad_configuration_raises(kwargs: dict[str, object], match: str) -> None:
    args: dict[str, object] = {"rate": 1000.0}
    args.update(kwargs)
    rate = args.pop("rate")
    with pytest.raises(ValueError, match=match):
        StreamDecoder(MODEL, rate, **args, attitude="integrate")  # type: ignore[arg-type]


@pytest.mark.parametrize("shape", [(10, 11), (10,), (2, 10, 12), (10, 13)])
def test_bad_force_shapes_raise(shape: tuple[int, ...]) -> None:
    with pytest.raises(ValueError, match=r"\(N, 12\)"):
        decode(MODEL, np.zeros(shape), 1000.0, attitude="integrate")
    with pytest.raises(ValueError, match=r"\(N, 12\)"):
        StreamDecoder(MODEL, 1000.0, attitude="integrate").push(np.zeros(shape))


def test_tare_removes_offsets_not_gravity() -> None:
    offsets = np.random.default_rng(4).normal(scale=0.3, size=12)  # N
    rest = np.tile(MODEL.rest_forces(), (500, 1)) + offsets
    est = tare(MODEL, rest)
    assert np.allclose(est, offsets, atol=1e-12)
    res = decode(MODEL, SHORT + offsets, 1000.0, tare=est, attitude="integrate")
    _assert_same(res, decode(MODEL, SHORT, 1000.0, attitude="integrate"), tol=1e-9)
    untared = decode(MODEL, SHORT + offsets, 1000.0, attitude="integrate")
    assert relative_difference(untared.acc, res.acc) > 1e-3  # the offsets mattered
    with pytest.raises(ValueError, match="forces_at_rest"):
        tare(MODEL, np.zeros((5, 11)))


def test_leak_bounds_the_drift_of_a_biased_channel() -> None:
    rest = _forces("rest", 60.0)
    biased = rest.copy()
    biased[:, 4] += 1e-3  # 1 mN bias on branch 5: a constant alpha_b error
    free = decode(MODEL, biased, 1000.0, attitude="integrate")
    leaky = decode(MODEL, biased, 1000.0, leak_hz=0.1, attitude="integrate")
    # Without the leak the rate grows linearly (~alpha_bias * t); with it, it settles
    # at alpha_bias / (2 pi f_c).
    alpha_bias = np.abs(free.body_rate[1] - free.body_rate[0]).max() * 1000.0
    assert np.abs(free.body_rate[-1]).max() == pytest.approx(alpha_bias * 60.0, rel=1e-3)
    settled = alpha_bias / (2 * math.pi * 0.1)
    assert np.abs(leaky.body_rate[-1]).max() == pytest.approx(settled, rel=1e-2)
    # Leak on: still split invariant.
    _assert_same(_streamed(biased, [777, 1, 30_000], leak_hz=0.1), leaky)
    # Off by default: the paper's case is unaffected by a leak that is not asked for.
    assert StreamDecoder(MODEL, 1000.0, attitude="integrate").integrator.lam == 1.0  # type: ignore[union-attr]


@pytest.mark.parametrize("attitude", ["integrate", "fused"])
def test_ground_frame_outputs_are_the_body_frame_ones_rotated(attitude: str) -> None:
    """a = R(q) f + g and e = R(q) alpha_b sample by sample, R from each sample's own
    quaternion by the textbook matrix (not the decoder's rotation kernel), to 1e-12;
    and a and e come sample-major (n, 3), as the wire and the view read them."""
    forces = _forces("sustained-rotation", 1.0)
    dec = StreamDecoder(MODEL, 1000.0, attitude=attitude)
    parts = [dec.push(forces[i:i + 300]) for i in range(0, len(forces), 300)] + [dec.flush()]
    for part in parts[:-1]:
        assert part.acc.flags.c_contiguous and part.eps.flags.c_contiguous
    res = DecodeResult.concatenate(parts)
    q = res.quat / np.linalg.norm(res.quat, axis=1)[:, None]
    x, y, z, w = q.T
    r = np.empty((len(res), 3, 3))
    r[:, 0] = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], 1)
    r[:, 1] = np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], 1)
    r[:, 2] = np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], 1)
    acc = np.einsum("nij,nj->ni", r, res.specific_force) + MODEL.g
    eps = np.einsum("nij,nj->ni", r, res.eps_body)
    assert relative_difference(res.acc, acc) <= 1e-12
    assert relative_difference(res.eps, eps) <= 1e-12
