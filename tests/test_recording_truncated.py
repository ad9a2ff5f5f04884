"""Truncated files: a clear error, reading what is readable, `recover` at every cut."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from recording import reader, synth
from recording.recover import recover
from recording.writer import Recorder
from wire import codec
from wire.messages import TOPIC_FORCES


def _live_recording(
    tmp_path: Path, flushes: int = 4, per_flush: int = 5
) -> tuple[Path, list[bytes], Recorder]:
    """A recording still open (as after a kill -9): `flushes` complete chunks + an open one."""
    rec = Recorder(tmp_path / "rec", config_text="cfg", calibration_text="cal")
    sent = []
    for i in range(flushes * per_flush + 3):
        p = codec.encode(synth.force_block(i * 50, 50))
        rec.write(TOPIC_FORCES, p, 10**18 + i, 10**18 + i, i)
        sent.append(p)
        if (i + 1) % per_flush == 0 and i < flushes * per_flush:
            rec.flush()
    assert rec.current_path is not None
    return rec.current_path, sent, rec


def test_truncated_file_error_names_the_file_and_recover(tmp_path: Path) -> None:
    path, _, _ = _live_recording(tmp_path)
    with pytest.raises(reader.TruncatedRecordingError) as err:
        reader.load(path)
    text = str(err.value)
    assert str(path) in text and f"sixaxis recover {path}" in text
    with pytest.raises(reader.TruncatedRecordingError):
        reader.info(path)


def test_read_what_is_readable_when_asked(tmp_path: Path) -> None:
    path, sent, _ = _live_recording(tmp_path)
    got = [m.payload for m in reader.iter_raw(path, allow_truncated=True)]
    assert got == sent[:20]  # the 4 flushed chunks; the open chunk is not on disk
    data = reader.load(path, allow_truncated=True)
    assert data[TOPIC_FORCES]["volts"].shape == (20 * 50, 12)
    inf = reader.info(path, allow_truncated=True)
    assert not inf.complete and inf.config_text == "cfg" and inf.message_counts[TOPIC_FORCES] == 20


def test_recover_every_cut_point(tmp_path: Path) -> None:
    """Cut the file at many offsets: recovered = the messages of the complete chunks before."""
    _, sent, rec = _live_recording(tmp_path, flushes=3, per_flush=2)
    rec.close()
    full = rec.files[0].read_bytes()
    # Where each chunk ends, from the index: messages in chunks ending before a cut survive.
    with open(rec.files[0], "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    ends = [(c.chunk_start_offset + c.chunk_length) for c in chunks]
    per_chunk = [2, 2, 2, 3]
    assert len(chunks) == 4
    step = max(1, len(full) // 150)
    last = -1
    for cut in range(8, len(full) - 1, step):
        p = tmp_path / "cut.mcap"
        p.write_bytes(full[:cut])
        res = recover(p, tmp_path / "out.mcap")
        expected = sum(n for n, e in zip(per_chunk, ends, strict=True) if e <= cut)
        assert res.messages == expected, (cut, res)
        assert res.messages >= last
        last = res.messages
        got = [m.payload for m in reader.iter_raw(res.output)]  # valid: footer, CRCs
        assert got == sent[:expected]
        assert 0 <= res.unreadable_bytes <= cut
    assert last == len(sent)


def test_recover_keeps_config_and_reports_bytes(tmp_path: Path) -> None:
    path, _, _ = _live_recording(tmp_path)
    data = path.read_bytes() + b"\x06\xff\xff\x00\x00partial chunk"
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(data)
    res = recover(cut)
    assert res.output == tmp_path / "killed.recovered.mcap"
    assert res.messages == 20 and not res.was_complete
    assert res.unreadable_bytes == len(b"\x06\xff\xff\x00\x00partial chunk")
    inf = reader.info(res.output)
    assert inf.complete and inf.config_text == "cfg" and inf.calibration_text == "cal"
    with open(res.output, "rb") as f:
        assert sum(1 for _ in make_reader(f, validate_crcs=True).iter_messages()) == 20


def test_corrupt_chunk_is_skipped_not_fatal(tmp_path: Path) -> None:
    _, sent, rec = _live_recording(tmp_path, flushes=3, per_flush=2)
    rec.close()
    raw = bytearray(rec.files[0].read_bytes())
    with open(rec.files[0], "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    second = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[1]
    pos = second.chunk_start_offset + second.chunk_length - 10  # inside the compressed data
    raw[pos] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(raw[: len(raw) - 40]))  # and truncated
    res = recover(bad, tmp_path / "bad.rec.mcap")
    assert res.bad_chunks == 1 and res.messages == 2 + 2 + 3
    assert [m.payload for m in reader.iter_raw(res.output)] == sent[:2] + sent[4:]


def test_recover_command_prints_counts(tmp_path: Path) -> None:
    path, _, _ = _live_recording(tmp_path)
    out = tmp_path / "o.mcap"
    r = subprocess.run([sys.executable, "-m", "sixaxis.cli", "recover", str(path), "-o", str(out)],
                       capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 0, r.stderr
    assert "kept 20 messages" in r.stdout and "bytes unreadable" in r.stdout
    assert "(100.0 %)" in r.stderr and "MB/s" in r.stderr  # the progress line
    assert reader.is_complete(out)
    r = subprocess.run([sys.executable, "-m", "sixaxis.cli", "recover", str(tmp_path / "nope")],
                       capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 1 and "nope" in r.stderr


def test_corrupt_complete_file_names_the_file(tmp_path: Path) -> None:
    _, _, rec = _live_recording(tmp_path, flushes=2, per_flush=2)
    rec.close()
    raw = bytearray(rec.files[0].read_bytes())
    with open(rec.files[0], "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    c = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[0]
    raw[c.chunk_start_offset + c.chunk_length - 10] ^= 0xFF
    bad = tmp_path / "corrupt.mcap"
    bad.write_bytes(bytes(raw))
    with pytest.raises(reader.RecordingError, match=r"corrupt\.mcap: corrupt recording"):
        reader.load(bad)
