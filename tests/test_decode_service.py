"""The decoder service's bookkeeping: indices, gaps, restarts, tare, auto-mask, views."""

from __future__ import annotations

import gc
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from ports import free_ports

import decoder
from config import daemon
from daq.sim import SimForceSource
from decoder import health
from sixaxis import decode as decode_module
from sixaxis.decode import (
    FLAG_AFTER_GAP,
    CheckpointWriter,
    DecodeService,
    GcPauses,
    freeze_startup_objects,
)
from wire import bus
from wire.messages import DecodedBlock, ForceBlock, Status, ViewSample


def _blocks(url: str, n_blocks: int) -> tuple[list[ForceBlock], SimForceSource]:
    src = SimForceSource(url)
    src.start()
    out = []
    for _ in range(n_blocks):
        ev = src.read(1.0)
        assert isinstance(ev, ForceBlock)
        out.append(ev)
    return out, src


def _decoded(msgs: list) -> list[DecodedBlock]:
    return [m for m in msgs if isinstance(m, DecodedBlock)]


def _cat(blocks: list[DecodedBlock], name: str) -> np.ndarray:
    return np.concatenate([getattr(b, name) for b in blocks])


URL = "sim://paper-table1?rate=1000&realtime=false&ac=false&noise=0&block_ms=50"


def test_service_output_equals_one_shot_decode() -> None:
    cfg = daemon.load(None)
    svc = DecodeService(cfg)
    blocks, _ = _blocks(URL, 20)
    out: list = []
    for b in blocks:
        out += svc.handle(b)
    out += svc.finish()
    dec = _decoded(out)
    # indices are contiguous acquisition indices from 0
    firsts = [d.header.first_sample for d in dec]
    lengths = [d.acc.shape[0] for d in dec]
    assert firsts[0] == 0
    assert all(f + n == g for f, n, g in zip(firsts, lengths, firsts[1:], strict=False))
    assert sum(lengths) == 1000
    forces = np.concatenate([b.newtons() for b in blocks])
    ref = decoder.decode(svc.model, forces, 1000.0)
    np.testing.assert_allclose(_cat(dec, "acc"), ref.acc, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(_cat(dec, "quat"), ref.quat, rtol=1e-12, atol=1e-12)
    views = [m for m in out if isinstance(m, ViewSample)]
    assert 0 < len(views) <= 1000 * cfg.decoder.view_rate_hz / 1000 + 1
    step = views[1].header.first_sample - views[0].header.first_sample
    assert step == round(1000 / cfg.decoder.view_rate_hz)


def test_timestamps_follow_the_sample_index() -> None:
    svc = DecodeService(daemon.load(None))
    blocks, _ = _blocks(URL, 3)
    dec = _decoded([m for b in blocks for m in svc.handle(b)])
    b0 = blocks[0].header
    for d in dec:
        expected = b0.utc_ns + round((d.header.first_sample - b0.first_sample) * 1e6)
        assert abs(d.header.utc_ns - expected) <= 1


def test_gap_starts_a_new_stream_and_flags_it() -> None:
    svc = DecodeService(daemon.load(None))
    blocks, _ = _blocks(URL, 6)
    out: list = []
    for i, b in enumerate(blocks):
        if i == 3:
            continue  # 50 samples lost on the bus
        out += svc.handle(b)
    out += svc.finish()
    dec = _decoded(out)
    assert svc.stats.gaps == 1 and svc.stats.lost_samples == 50
    idx = np.concatenate([np.arange(d.header.first_sample, d.header.first_sample + len(d.acc))
                          for d in dec])
    expected = np.concatenate([np.arange(0, 150), np.arange(200, 300)])
    np.testing.assert_array_equal(idx, expected)  # every sample received is decoded once
    flags = _cat(dec, "flags")
    assert not (flags[:150] & FLAG_AFTER_GAP).any()
    assert (flags[150:] & FLAG_AFTER_GAP).all()


def test_source_restart_starts_a_new_stream() -> None:
    svc = DecodeService(daemon.load(None))
    blocks, _ = _blocks(URL, 2)
    again, _ = _blocks(URL, 2)
    out = [m for b in blocks + again for m in svc.handle(b)] + svc.finish()
    assert svc.stats.restarts == 1
    assert sum(len(d.acc) for d in _decoded(out)) == 200


def test_dead_channel_is_masked_after_two_periods_and_decoding_goes_on() -> None:
    url = URL.replace("noise=0", "noise=0") + "&dead=3"
    svc = DecodeService(daemon.load(None))
    blocks, _ = _blocks(url, 6)
    statuses: list[Status] = []
    for b in blocks[:2]:
        svc.handle(b)
    statuses += [m for m in svc.status() if isinstance(m, Status)]
    assert svc.mask.all()  # one bad period is only a suspicion
    for b in blocks[2:4]:
        svc.handle(b)
    statuses += [m for m in svc.status() if isinstance(m, Status)]
    assert not svc.mask[3] and svc.mask.sum() == 11
    warning = [s for s in statuses if s.level == "warning" and "masked" in s.text]
    assert warning and "channel(s) 4" in warning[0].text
    assert statuses[-1].channel_ok[3] is False
    out = [m for b in blocks[4:] for m in svc.handle(b)]
    dec = _decoded(out)
    assert dec and (dec[-1].flags & decoder.FLAG_MASKED).all()


def test_malformed_block_is_counted_not_raised() -> None:
    svc = DecodeService(daemon.load(None))
    blocks, _ = _blocks(URL, 1)
    bad = blocks[0]
    bad.volts = bad.volts[:, :11]
    assert svc.handle(bad) == []
    assert svc.stats.bad_blocks == 1


@pytest.mark.parametrize("method", ["paper", "default"])
def test_decoded_motion_matches_the_simulated_truth(method: str) -> None:
    cfg = daemon.load(None)
    cfg.decoder.method = method
    svc = DecodeService(cfg)
    src = SimForceSource(URL)
    src.start()
    truth_acc, truth_eps, out = [], [], []
    for _ in range(20):
        b = src.read(1.0)
        assert isinstance(b, ForceBlock) and src.truth is not None
        truth_acc.append(src.truth.acc)
        truth_eps.append(src.truth.eps)
        out += svc.handle(b)
    out += svc.finish()
    dec = _decoded(out)
    da = decoder.error_percent(_cat(dec, "acc"), np.concatenate(truth_acc))
    de = decoder.error_percent(_cat(dec, "eps"), np.concatenate(truth_eps))
    limit = 0.05 if method == "paper" else 1e-3
    assert da < limit and de < limit, (da, de)


def _angle(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Rotation angle (rad) between unit quaternions, per row."""
    dot = np.abs(np.sum(q1 * q2, axis=-1))
    return 2.0 * np.arccos(np.clip(dot, -1.0, 1.0))


@pytest.mark.parametrize("method", ["default", "paper"])
def test_a_short_gap_is_bridged_from_the_last_state(method: str) -> None:
    url = "sim://sustained-rotation?rate=1000&realtime=false&ac=false&noise=0&block_ms=5"
    cfg = daemon.load(None)
    cfg.decoder.method = method
    svc = DecodeService(cfg)
    src = SimForceSource(url)
    src.start()
    out: list = []
    quats = {}
    for i in range(200):  # 1 s; the pedestal turns at up to ~30 rad/s
        b = src.read(1.0)
        assert isinstance(b, ForceBlock) and src.truth is not None
        for k, q in enumerate(src.truth.quat):
            quats[b.header.first_sample + k] = q
        if i == 120:
            continue  # 5 samples lost
        out += svc.handle(b)
    out += svc.finish()
    dec = _decoded(out)
    after = [d for d in dec if d.header.first_sample >= 605]
    q_dec = np.concatenate([d.quat for d in after])
    idx = np.concatenate([np.arange(d.header.first_sample, d.header.first_sample + len(d.quat))
                          for d in after])
    q_true = np.array([quats[i] for i in idx])
    err = _angle(q_dec / np.linalg.norm(q_dec, axis=1)[:, None], q_true)
    # Constant-rate bridging over the 6 ms from the last decoded sample errs by about
    # 1/2 |alpha| dt^2 = 0.5 * 517 * 0.006^2 = 9.3 mrad (the paper method adds its own
    # drift); restarting from rest would be off by the whole angle turned so far.
    bound = 0.5 * 517.0 * 0.006**2
    assert err[0] < (1.5 if method == "default" else 3.0) * bound, err[0]
    assert _angle(q_true[:1], np.array([[0.0, 0.0, 0.0, 1.0]]))[0] > 50 * bound


def test_channel_verdict_per_block_is_health_channel_ok_over_the_period() -> None:
    """The status counts implicated samples block by block: the verdict must be the one
    health.channel_ok gives over all of the period's flags, at the 1 % edge too."""
    svc = DecodeService(daemon.load(None))
    rng = np.random.default_rng(1)
    parts = []
    for n, hits in ((3000, {2: 30, 5: 29, 7: 0}), (7000, {2: 70, 5: 70, 7: 200})):
        flags = np.zeros(n, dtype=np.uint32)
        for ch, k in hits.items():
            flags[rng.choice(n, k, replace=False)] |= np.uint32(health.channel_flag(ch))
        flags[::97] |= np.uint32(decoder.FLAG_RESIDUAL)  # not a channel bit
        parts.append(flags)
        svc._count_channel_flags(flags)
    svc.auto_mask = False
    status = [m for m in svc.status() if isinstance(m, Status)][-1]
    expected = health.channel_ok(np.concatenate(parts))
    assert status.channel_ok == expected
    assert expected[2] is False and expected[5] is True and expected[7] is False
    # the next period starts from zero
    status = [m for m in svc.status() if isinstance(m, Status)][-1]
    assert status.channel_ok == [True] * 12


def test_checkpoint_writer_hands_over_and_keeps_only_the_newest() -> None:
    entered, release = threading.Event(), threading.Event()
    written: list[dict[str, Any]] = []

    def slow(path: Path, state: dict[str, Any]) -> None:
        entered.set()
        assert release.wait(10.0)
        written.append(state)

    w = CheckpointWriter(Path("unused"), write=slow)
    t0 = time.monotonic()
    w.submit({"n": 1})
    assert entered.wait(10.0)
    w.submit({"n": 2})
    w.submit({"n": 3})  # replaces 2, never written
    assert time.monotonic() - t0 < 1.0  # submit does not wait for the write
    release.set()
    assert w.flush(10.0)
    w.close()
    assert written == [{"n": 1}, {"n": 3}]
    c = w.counters()
    assert c["checkpoint.writes"] == 2 and c["checkpoint.replaced"] == 1
    assert c["checkpoint.errors"] == 0


def test_checkpoint_writer_counts_a_failed_write_and_goes_on(tmp_path: Path) -> None:
    calls = []

    def failing(path: Path, state: dict[str, Any]) -> None:
        calls.append(state)
        if len(calls) == 1:
            raise OSError(28, "No space left on device")
        decode_module.write_state(path, state)

    w = CheckpointWriter(tmp_path / "decoder.json", write=failing)
    w.submit({"n": 1})
    assert w.flush(10.0)
    w.submit({"n": 2})
    w.close()
    assert w.counters()["checkpoint.errors"] == 1
    assert (tmp_path / "decoder.json").read_text() == '{"n": 2}'


def test_gc_pauses_and_frozen_start_up_objects() -> None:
    pauses = GcPauses()
    pauses.install()
    try:
        gc.collect()
    finally:
        pauses.remove()
    c = pauses.counters()
    assert c["gc.collections"] >= 1 and c["gc.full_collections"] >= 1
    assert c["gc.pause_max_us"] >= 0 and pauses.counters()["gc.pause_max_us"] == 0
    try:
        assert freeze_startup_objects() > 1000  # at least the modules' objects
        frozen = gc.get_freeze_count()
        t0 = time.perf_counter()
        gc.collect()
        assert gc.get_freeze_count() == frozen  # a full collection leaves them be
        assert time.perf_counter() - t0 < 1.0
    finally:
        gc.unfreeze()


def test_run_goes_on_decoding_while_a_checkpoint_write_waits_for_the_disk(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """run() writes the checkpoint in its own thread: an fsync that takes long (a disk
    busy with the recording) must not hold the decoded topic back."""
    entered, release = threading.Event(), threading.Event()
    states: list[dict[str, Any]] = []

    def stuck(path: Path, state: dict[str, Any]) -> None:
        entered.set()
        release.wait(20.0)
        states.append(state)

    monkeypatch.setattr(decode_module, "write_state", stuck)
    p_in, p_out = free_ports(2)
    cfg = daemon.load(None)
    cfg.acquire.endpoint = f"tcp://127.0.0.1:{p_in}"
    cfg.decoder.endpoint = f"tcp://127.0.0.1:{p_out}"
    cfg.acquire.imu = ""
    cfg.bus.backlog_s = 0.0
    cfg.service.state_dir = str(tmp_path / "state")
    cfg.service.status_period_s = 0.2
    svc = DecodeService(cfg)
    blocks, _ = _blocks(URL, 60)  # 3 s at 1 kHz
    stop = threading.Event()
    src = bus.Publisher(cfg.acquire.endpoint, backlog_s=0)
    out = bus.Subscriber([cfg.decoder.endpoint], topics=["decoded", "status"])
    th = threading.Thread(target=svc.run, args=(stop,), daemon=True)
    th.start()
    try:
        assert src.wait_for_subscribers(1, timeout=60.0)
        got: list[DecodedBlock] = []
        during: list[DecodedBlock] = []
        statuses: list[Status] = []
        for i, b in enumerate(blocks):
            src.publish(b)
            deadline = time.monotonic() + 0.05
            while (left := deadline - time.monotonic()) > 0:
                item = out.recv(timeout=left)
                if item is None:
                    continue
                if isinstance(item.message, DecodedBlock):
                    got.append(item.message)
                    if entered.is_set() and not release.is_set():
                        during.append(item.message)
                elif isinstance(item.message, Status):
                    statuses.append(item.message)
            if i == 45:
                release.set()
        assert entered.is_set(), "no checkpoint was written"
        # while the first write hung (block 45 on), decoding went on
        assert len(during) >= 10, (len(during), len(got))
    finally:
        release.set()
        stop.set()
        th.join(30.0)
        src.close()
        out.close()
    assert not th.is_alive()
    # the final state is written before run() returns: the last sample decoded
    assert states and states[-1]["last_sample"] == 2999
    running = [s for s in statuses if s.text == "running"]
    assert running and "checkpoint.write_max_us" in running[-1].counters
    assert "gc.pause_max_us" in running[-1].counters
    gc.unfreeze()  # run() froze this test process's objects
