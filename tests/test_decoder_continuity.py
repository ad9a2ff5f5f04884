"""Decoder continuity: a restarted decoder resumes from its checkpoint, and flags the
samples whose attitude it cannot vouch for (FLAG_RESET)."""

from __future__ import annotations

import json
import os
import re
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from liverun import start_run
from ports import free_ports

import decoder
from config import daemon
from daq.sim import SimForceSource
from decoder.simulate import SCENARIOS, simulate
from recording import reader
from sixaxis.decode import (
    CHECKPOINT_FILE,
    FLAG_AFTER_GAP,
    FLAG_RESET,
    DecodeService,
    covering,
    recorded_since,
)
from wire.messages import DecodedBlock, ForceBlock, Status

URL = "sim://paper-table1?rate=1000&realtime=false&ac=false&noise=0&block_ms=50"


def _blocks(n: int, url: str = URL) -> list[ForceBlock]:
    src = SimForceSource(url)
    src.start()
    out = []
    for _ in range(n):
        b = src.read(1.0)
        assert isinstance(b, ForceBlock)
        out.append(b)
    return out


def _decoded(msgs: list) -> list[DecodedBlock]:
    return [m for m in msgs if isinstance(m, DecodedBlock)]


def _cat(dec: list[DecodedBlock], name: str) -> np.ndarray:
    return np.concatenate([getattr(d, name) for d in dec])


def _idx(dec: list[DecodedBlock]) -> np.ndarray:
    return np.concatenate([np.arange(d.header.first_sample, d.header.first_sample + len(d.acc))
                           for d in dec])


def _cfg(attitude: str, tmp: Path) -> daemon.DaemonConfig:
    cfg = daemon.load(None)
    cfg.decoder.attitude = attitude
    cfg.service.state_dir = str(tmp / "state")
    return cfg


def _angle(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Rotation angle (rad) between unit quaternions, per row."""
    dot = np.abs(np.sum(q1 * q2, axis=-1))
    return np.asarray(2.0 * np.arccos(np.clip(dot, -1.0, 1.0)))


@pytest.mark.parametrize("attitude", ["integrate", "fused"])
def test_checkpoint_resumes_a_short_restart(tmp_path: Path, attitude: str) -> None:
    """A restart that loses 6 samples: bridged from the checkpoint as a gap is, counted.
    The bridge's error is predicted (1/2 |alpha| dt^2 = 0.7 deg at the first sample, then
    |alpha| dt = 3.6 rad/s of rate error on the paper's 500 rad/s^2 motion): samples stay
    unflagged only while the prediction is under decoder.reset_sigma_deg, and on every
    unflagged sample the orientation is indeed that close to the truth."""
    cfg = _cfg(attitude, tmp_path)
    blocks = _blocks(40, URL.replace("block_ms=50", "block_ms=5"))
    first = DecodeService(cfg)
    for b in blocks[:20]:
        first.handle(b)
    first.status()
    path = tmp_path / "state" / CHECKPOINT_FILE
    assert first.write_checkpoint(path)
    state = json.loads(path.read_text())
    assert state["last_sample"] == 98  # one sample of look-ahead is not decoded yet
    assert (state["attitude_state"] is not None) == (attitude == "fused")
    assert not list(path.parent.glob(".*"))  # no temporary file left behind
    second = DecodeService(cfg)
    assert second.load_checkpoint(path)
    out = [m for b in blocks[21:] for m in second.handle(b)] + second.finish()
    dec = _decoded(out)
    idx = _idx(dec)
    assert idx[0] == 105
    assert second.stats.process_restarts == 1 and second.stats.lost_samples == 6
    flags = _cat(dec, "flags")
    assert (flags & FLAG_AFTER_GAP).all()
    reset = (flags & FLAG_RESET) != 0
    assert not reset[0] and reset[-1]
    truth = simulate(SCENARIOS["paper-table1"], 1000.0, 0.2)
    err = _angle(_cat(dec, "quat"), truth.quat[idx])
    assert err[0] < 0.5 * 517.0 * 0.007**2, err[0]  # the bridge: from rest it would be 0.4 rad
    assert err[~reset].max() <= np.radians(cfg.decoder.reset_sigma_deg)
    assert err[-1] > np.radians(cfg.decoder.reset_sigma_deg)  # the flags were right to go on


def test_unbridgeable_restart_flags_every_sample_with_integrate(tmp_path: Path) -> None:
    cfg = _cfg("integrate", tmp_path)
    blocks = _blocks(40)
    first = DecodeService(cfg)
    for b in blocks[:10]:
        first.handle(b)
    first.status()
    path = tmp_path / "state" / CHECKPOINT_FILE
    first.write_checkpoint(path)
    second = DecodeService(cfg)
    second.load_checkpoint(path)
    out = [m for b in blocks[30:] for m in second.handle(b)]  # 1 s lost at ~500 rad/s^2
    flags = _cat(_decoded(out), "flags")
    assert (flags & FLAG_RESET).all()
    status = [m for m in second.status() if isinstance(m, Status)][-1]
    assert status.counters["process_restarts"] == 1
    assert status.counters["reset_flagged"] == len(flags)
    assert status.counters["attitude.trusted"] == 0
    # ... and the distrust survives the next restart (it is in the checkpoint)
    second.write_checkpoint(path)
    assert json.loads(path.read_text())["trusted"] is False


def test_new_acquisition_ignores_the_checkpoint(tmp_path: Path) -> None:
    cfg = _cfg("integrate", tmp_path)
    blocks = _blocks(10)
    first = DecodeService(cfg)
    for b in blocks:
        first.handle(b)
    path = tmp_path / "state" / CHECKPOINT_FILE
    first.write_checkpoint(path)
    second = DecodeService(cfg)
    second.load_checkpoint(path)
    dec = _decoded([m for b in _blocks(4) for m in second.handle(b)])  # from sample 0
    assert not (_cat(dec, "flags") & (FLAG_RESET | FLAG_AFTER_GAP)).any()
    assert second.stats.process_restarts == 0


def test_start_in_the_middle_without_a_checkpoint_is_flagged(tmp_path: Path) -> None:
    svc = DecodeService(_cfg("integrate", tmp_path))
    dec = _decoded([m for b in _blocks(6)[3:] for m in svc.handle(b)])
    assert (_cat(dec, "flags") & FLAG_RESET).all()


def test_a_broken_checkpoint_is_ignored(tmp_path: Path) -> None:
    path = tmp_path / CHECKPOINT_FILE
    svc = DecodeService(_cfg("integrate", tmp_path))
    for text in ("{", "[]", json.dumps({"version": 1}), json.dumps({"version": 99})):
        path.write_text(text)
        assert not svc.load_checkpoint(path)
    assert not svc.load_checkpoint(tmp_path / "absent.json")


@pytest.mark.parametrize("start", [3648, 3798])  # two phases of the paper's 5 Hz motion
def test_resume_at_the_checkpoint_sample_is_seamless(tmp_path: Path, start: int) -> None:
    """What the catch-up does: a new process starts at the checkpoint's own sample (the
    forces from the recording) and goes on as if never stopped, thanks to the start-slope
    correction (without it the body rate is off by ~4e-7 rad/s for good)."""
    cfg = _cfg("integrate", tmp_path)
    blocks = _blocks(120)
    ref = DecodeService(cfg)
    ref_out = [m for b in blocks for m in ref.handle(b)] + ref.finish()
    ref_q = dict(zip(_idx(_decoded(ref_out)), _cat(_decoded(ref_out), "quat"), strict=True))
    first = DecodeService(cfg)
    for b in blocks:
        first.handle(b)
        if first._last_sample >= start:
            break
    path = tmp_path / CHECKPOINT_FILE
    first.write_checkpoint(path)
    last = json.loads(path.read_text())["last_sample"]
    for corrected in (True, False):
        second = DecodeService(cfg)
        second.load_checkpoint(path)
        if corrected:
            second._rate_correction = second._restart_correction(blocks, last)
        second.suppress_until = last
        resumed = covering(blocks, last, 6000) or []
        out = [m for b in resumed + blocks[120:] for m in second.handle(b)]
        dec = _decoded(out)
        assert _idx(dec)[0] == last + 1  # the checkpoint's sample is not published again
        err = max(float(np.abs(q - ref_q[i]).max()) for i, q in zip(_idx(dec), _cat(dec, "quat"),
                                                                     strict=True))
        if corrected:
            assert err < 1e-9, err
            assert second.stats.lost_samples == 0 and second.stats.process_restarts == 1
            assert not (_cat(dec, "flags") & (FLAG_RESET | FLAG_AFTER_GAP)).any()
        else:
            assert err > 1e-8, err  # the correction matters at this accuracy


def test_covering_trims_and_refuses_holes() -> None:
    blocks = _blocks(4)  # 0..199
    got = covering(blocks, 30, 120)
    assert got is not None
    np.testing.assert_array_equal(np.concatenate([b.volts for b in got]),
                                  np.concatenate([b.volts for b in blocks])[30:120])
    assert got[0].header.first_sample == 30
    assert got[0].header.mono_ns == blocks[0].header.mono_ns + 30_000_000
    assert covering([blocks[0], blocks[2]], 30, 120) is None
    assert covering(blocks, 150, 260) is None


def test_iter_recent_reads_a_recording_being_written(tmp_path: Path) -> None:
    """The catch-up reads the recorder's open file: complete chunks only, old ones skipped."""
    from recording.writer import Recorder
    from wire import codec

    rec = Recorder(tmp_path, config_text="", calibration_text="", chunk_size=4096)
    blocks = _blocks(40)
    t0 = time.time_ns() - 10**10  # recent: recorded_since looks at recently modified files
    for i, b in enumerate(blocks):
        rec.write(b.TOPIC, codec.encode(b), t0 + i * 50_000_000, b.header.utc_ns, i)
    rec.flush()
    path = rec.current_path
    assert path is not None and not reader.is_complete(path)
    got = [codec.decode(m.topic, m.payload) for m in
           reader.iter_recent(path, t0 + 30 * 50_000_000, ["raw/forces"])]
    assert [g.header.first_sample for g in got] == [b.header.first_sample for b in blocks[30:]]
    forces, imus, last = recorded_since(tmp_path, t0 + 35 * 50_000_000)
    assert [f.header.first_sample for f in forces] == [b.header.first_sample for b in blocks[35:]]
    assert imus == [] and last == -1
    rec.close()


# -- a real daemon, its decoder SIGKILLed ------------------------------------------------


def _uninterrupted(data: dict[str, reader.TopicData], cfg: Path, kill: int) -> float:
    """δa from sample `kill` on of the decode service run without a restart over the
    recorded raw messages (in recorded order; a status, which applies the IMU clock
    offset, every second)."""
    svc = DecodeService(daemon.load(cfg), clock=lambda: 0.0)
    raw = sorted([(int(t), m) for topic in ("raw/forces", "raw/imu")
                  for t, m in zip(data[topic].log_time_ns, _messages(data, topic),
                                  strict=True)], key=lambda x: x[0])
    out: list = []
    for _, m in raw:
        out += svc.handle(m)
        if isinstance(m, ForceBlock) and m.header.first_sample % 1000 == 0:
            svc.status()
    out += svc.finish()
    dec = _decoded(out)
    idx, acc = _idx(dec), _cat(dec, "acc")
    sel = idx >= kill
    truth = simulate(SCENARIOS["paper-table1"], 1000.0, (idx[-1] + 1) / 1000.0)
    return float(decoder.error_percent(acc[sel], truth.acc[idx[sel]]))


def _messages(data: dict[str, reader.TopicData], topic: str) -> list:
    return data[topic].messages



@pytest.mark.parametrize(("attitude", "catch_up"),
                         [("integrate", True), ("fused", True), ("integrate", False)])
def test_sigkilled_decoder_resumes_or_flags(tmp_path: Path, attitude: str, catch_up: bool
                                            ) -> None:
    """`sixaxis run` on the noise-free simulator; its decoder process is SIGKILLed after
    ~4 s, restarted by the supervisor, and the run stopped ~2 s after it resumed (by what
    the live line counts, not by the clock: a loaded machine is slower). From the
    recording: after the restart, δa is back within 10x its pre-kill level, or every
    sample until then carries FLAG_RESET.
    With the catch-up (default) the restarted decoder decodes what it missed from the
    recording; without it (decoder.catch_up_s = 0) it bridges the gap."""
    p1, p2, p3 = free_ports(3)
    cfg = tmp_path / "daemon.toml"
    cfg.write_text(
        "[acquire]\n"
        'daq = "sim://paper-table1?rate=1000&ac=false&noise=0&block_ms=50"\n'
        'imu = "sim://paper-table1?rate=200"\n'
        f'endpoint = "tcp://127.0.0.1:{p1}"\n'
        "[decoder]\n"
        f'endpoint = "tcp://127.0.0.1:{p2}"\n'
        f'attitude = "{attitude}"\n'
        f"catch_up_s = {4.0 if catch_up else 0.0}\n"
        "[recorder]\n"
        f'directory = "{tmp_path / "rec"}"\n'
        f'status_endpoint = "tcp://127.0.0.1:{p3}"\n'
        "[service]\n"
        f'state_dir = "{tmp_path / "state"}"\n'
    )
    run = start_run(cfg, cwd=tmp_path)  # stopped (SIGTERM) when the conditions below are met
    try:
        run.wait_samples("dec", 4000)  # decoding for ~4 s
        ckpt = tmp_path / "state" / CHECKPOINT_FILE
        run.wait_until("the decoder's checkpoint", ckpt.exists)
        os.kill(run.pid_of("decode"), signal.SIGKILL)
        run.pid_of("decode", after=1)  # restarted by the supervisor (after its 1 s delay)
        stalled = run.counts()[1]
        run.wait_until("decoded samples from the restarted decoder",
                       lambda: run.counts()[1] > stalled)
        # ~2 s of live decoding after the resume: its status counters are published
        run.wait_samples("dec", run.counts()[1] + 2000)
        run.proc.send_signal(signal.SIGTERM)
        run.finish()
    finally:
        run.kill()
    err = "".join(run.err)
    assert "decode exited with code -9" in err, err[-3000:]
    (path,) = sorted((tmp_path / "rec").glob("*.mcap"))
    data = reader.load(path)
    for topic in ("raw/forces", "raw/imu"):  # the messages too, for the yardstick
        data[topic].messages = list(reader.iter_messages(path, topics=[topic]))
    dec = data["decoded"]
    idx = dec.sample_index
    order = np.argsort(idx, kind="stable")
    idx, acc, flags = idx[order], dec["acc"][order], dec["flags"][order]
    assert np.unique(idx).size == idx.size  # no sample published twice
    statuses = [m for m in data["status"].messages
                if isinstance(m, Status) and m.component == "decoder" and m.text == "running"]
    last = statuses[-1].counters
    assert last["process_restarts"] == 1
    truth = simulate(SCENARIOS["paper-table1"], 1000.0, (idx[-1] + 1) / 1000.0)

    def da(sel: slice) -> float:
        return float(decoder.error_percent(acc[sel], truth.acc[idx[sel]]))

    caught = re.search(r"caught up from the recording: samples (\d+)\.\.(\d+)", err)
    assert bool(caught) == catch_up or catch_up, err[-3000:]
    if caught:  # the gap was decoded from the recorder's file: nothing lost or bridged
        a, b = int(caught.group(1)), int(caught.group(2))
        np.testing.assert_array_equal(idx, np.arange(idx.size))
        kill = int(np.searchsorted(idx, a))
        before, after = da(slice(0, kill)), da(slice(kill, None))
        # The fused filter's own error grows with time on this case (without any kill, from
        # ~1e-4 % over the first 4 s to ~0.1 % later): the yardstick after the restart is
        # the same decoder on the same recorded data without the kill.
        ref = _uninterrupted(data, cfg, a)
        print(f"\n{attitude}: caught up samples {a}..{b} ({b - a + 1}) from the recording; "
              f"da before the kill {before:.3g} %, after {after:.3g} % (without the kill, "
              f"same data: {ref:.3g} %); "
              f"FLAG_RESET on {int(((flags & FLAG_RESET) != 0).sum())} samples; status: "
              f"process_restarts {last['process_restarts']}, recovered_samples "
              f"{last['recovered_samples']}, lost_samples {last['lost_samples']}")
        assert before < (1e-3 if attitude == "integrate" else 1.0), before
        yardstick = before if attitude == "integrate" else max(before, ref)
        assert after <= 10 * yardstick, (after, before, ref)
        assert not (flags & FLAG_RESET).any()
        assert last["lost_samples"] == 0 and last["recovered_samples"] == b - a + 1
        return
    # Not in the recording in time: bridged, and flagged where the bridge is not trusted.
    jumps = np.flatnonzero(np.diff(idx) > 1)
    assert len(jumps) == 1, jumps  # the samples lost while the decoder was down
    kill = int(jumps[0]) + 1
    before = da(slice(0, kill))
    after_all = da(slice(kill, None))
    flagged = (flags[kill:] & FLAG_RESET) != 0
    trusted = np.flatnonzero(~flagged)
    first_ok = kill + int(trusted[0]) if len(trusted) else len(idx)
    after = da(slice(first_ok, None)) if first_ok < len(idx) else float("nan")
    print(f"\n{attitude}: lost {idx[kill] - idx[kill - 1] - 1} samples at {idx[kill - 1]}; "
          f"da before the kill {before:.3g} %, after the restart {after_all:.3g} % "
          f"(all samples), {after:.3g} % from the first unflagged one; "
          f"{int(flagged.sum())} of {len(flagged)} samples after the restart flagged; "
          f"status: reset_flagged {last['reset_flagged']}, lost_samples {last['lost_samples']}")
    # noise-free: integrate ~2e-6 %; fused with the Table 3 IMU well under 1 %
    assert before < (1e-3 if attitude == "integrate" else 1.0), before
    assert not (flags[:kill] & FLAG_RESET).any()
    assert (flags[kill:first_ok] & FLAG_RESET).all()
    assert first_ok == len(idx) or after <= 10 * before, (after, before)
    assert last["reset_flagged"] == int(flagged.sum())
    # Lost: the samples never decoded, plus those the killed process decoded after its
    # last checkpoint (up to a status period): the new one bridges from the checkpoint.
    gap = int(idx[kill] - idx[kill - 1] - 1)
    assert gap <= last["lost_samples"] <= gap + 1100
