"""`sixaxis export --foxglove`: a daemon recording rewritten as channels Foxglove decodes."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from foxglove_schemas import FOXGLOVE_SCHEMA_ENCODINGS, SchemaDecoder, resolve_path
from mcap.reader import make_reader
from recordings import RecordingFactory

from lab.inputs import open_run
from recording import reader
from sixaxis.cli import main
from viz.export import export_foxglove
from viz.layout import figures_layout, layout_json

ROOT = Path(__file__).resolve().parents[1]


def _read_all(path: Path) -> tuple[dict[str, Any], dict[str, list[tuple[int, dict[str, Any]]]]]:
    """Every message of `path` decoded against its channel's schema (CRCs validated):
    ({topic: channel info}, {topic: [(log_time, message)]})."""
    channels: dict[str, Any] = {}
    decoders: dict[int, SchemaDecoder] = {}
    out: dict[str, list[tuple[int, dict[str, Any]]]] = {}
    with open(path, "rb") as f:
        mcap = make_reader(f, validate_crcs=True)
        summary = mcap.get_summary()
        assert summary is not None
        for ch in summary.channels.values():
            schema = summary.schemas[ch.schema_id]
            # a schema encoding Foxglove supports, with its message encoding
            assert FOXGLOVE_SCHEMA_ENCODINGS.get(schema.encoding) == ch.message_encoding, ch
            decoders[ch.id] = SchemaDecoder(schema.name, schema.encoding, schema.data)
            channels[ch.topic] = {"schema": schema, "metadata": dict(ch.metadata),
                                  "encoding": ch.message_encoding}
        for _schema, ch, msg in mcap.iter_messages(log_time_order=False):
            out.setdefault(ch.topic, []).append((msg.log_time, decoders[ch.id].decode(msg.data)))
    return channels, out


@pytest.fixture(scope="module")
def exported(daemon_recordings: RecordingFactory, tmp_path_factory: pytest.TempPathFactory
             ) -> tuple[Path, Path, subprocess.CompletedProcess[str]]:
    src = daemon_recordings.get()
    dst = tmp_path_factory.mktemp("export") / "foxglove.mcap"
    proc = subprocess.run([sys.executable, "-m", "sixaxis.cli", "export", str(src), "-o",
                           str(dst), "--foxglove"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return src, dst, proc


Read = tuple[dict[str, Any], dict[str, list[tuple[int, dict[str, Any]]]]]


@pytest.fixture(scope="module")
def read_back(exported: tuple[Path, Path, subprocess.CompletedProcess[str]]) -> Read:
    return _read_all(exported[1])


def test_every_channel_decodes_against_its_schema_and_holds_every_sample(
        exported: tuple[Path, Path, subprocess.CompletedProcess[str]], read_back: Read) -> None:
    src, _, proc = exported
    channels, msgs = read_back
    assert {"/decoded", "/forces", "/imu", "/tf", "/tf_static", "/status", "/reference",
            "/error"} <= set(channels)
    assert channels["/tf"]["schema"].name == "foxglove.FrameTransform"
    assert channels["/status"]["schema"].name == "foxglove.Log"
    assert channels["/decoded"]["schema"].encoding == "jsonschema"
    data = reader.load(src, topics=["decoded", "raw/forces", "raw/imu"])
    dec, forces, imu = data["decoded"], data["raw/forces"], data["raw/imu"]
    # every sample, once, in order, with the recorded values (JSON keeps float64 exactly)
    got = msgs["/decoded"]
    assert [m["sample"] for _, m in got] == dec.sample_index.tolist()
    assert np.array_equal([[m["acc"][a] for a in "xyz"] for _, m in got], dec["acc"])
    assert np.array_equal([m["flags"] for _, m in got], dec["flags"])
    assert [m["sample"] for _, m in msgs["/forces"]] == forces.sample_index.tolist()
    assert np.allclose([m["f_n"] for _, m in msgs["/forces"]], forces.newtons(), rtol=0,
                       atol=1e-9)
    assert [m["sample"] for _, m in msgs["/imu"]] == imu.sample_index.tolist()
    # log time = the sample time in the message, increasing
    times = [t for t, _ in got]
    assert times == [m["timestamp"]["sec"] * 10**9 + m["timestamp"]["nsec"] for _, m in got]
    assert all(b > a for a, b in itertools.pairwise(times))
    meta = channels["/decoded"]["metadata"]
    assert (meta["sample_rate_hz"], meta["rate_hz"], meta["decimation"]) == ("1000", "1000", "1")
    # the attitude as a FrameTransform per sample: the decoded quaternion, ground -> pedestal
    tf = msgs["/tf"]
    assert len(tf) == len(got)
    first = tf[0][1]
    assert (first["parent_frame_id"], first["child_frame_id"]) == ("ground", "pedestal")
    q = [first["rotation"][k] for k in "xyzw"]
    assert q == pytest.approx(dec["quat"][0].tolist(), abs=1e-12)
    # status as Log messages (level INFO = 2 and up)
    assert any(m["name"] == "decoder" for _, m in msgs["/status"])
    assert "/decoded" in proc.stdout and "MB/s" in proc.stdout


def test_error_channel_is_eq39_against_the_simulated_truth(
        exported: tuple[Path, Path, subprocess.CompletedProcess[str]], read_back: Read) -> None:
    src = exported[0]
    _, msgs = read_back
    run = open_run(src, need=["decoded"])
    truth = run.sim_truth(run["decoded"].sample_index)
    assert truth is not None
    decoded = run["decoded"]["acc"]
    ref = np.array([[m["acc"][a] for a in "xyz"] for _, m in msgs["/reference"]])
    assert np.allclose(ref, truth.acc, rtol=0, atol=1e-9)
    # eq. 39 per axis: max |decoded - truth| / (max - min of the truth), in %
    expected = 100 * np.abs(decoded - truth.acc).max(0) / np.ptp(truth.acc, axis=0)
    pct = np.array([[m["acc_pct"][a] for a in "xyz"] for _, m in msgs["/error"]])
    assert pct.max(0) == pytest.approx(expected, rel=1e-6)
    assert float(expected.mean()) < 10  # the fused ground frame: a few % (README)


def test_layout_is_the_generated_one_and_its_paths_exist_in_the_export(read_back: Read) -> None:
    assert (ROOT / "docs" / "foxglove-layout.json").read_text() == layout_json()
    channels, _ = read_back
    layout = figures_layout()
    paths = [p["value"] for cfg in layout["configById"].values() for p in cfg.get("paths", [])]
    assert len(paths) >= 12 + 12 + 6
    for path in paths:
        topic, _, fields = path.partition(".")
        schema = json.loads(channels[topic]["schema"].data)
        assert resolve_path(schema, fields), path
    assert layout["configById"]["RosOut!status"]["topicToRender"] in channels
    panels = set(layout["configById"])
    tree = json.dumps(layout["layout"])
    assert all(f'"{p}"' in tree for p in panels)  # every configured panel is on screen


def test_decimation_states_its_rate(daemon_recordings: RecordingFactory, tmp_path: Path) -> None:
    src = daemon_recordings.get()
    stats = export_foxglove(src, tmp_path / "slow.mcap", max_rate_hz=250.0)
    channels, msgs = _read_all(tmp_path / "slow.mcap")
    samples = [m["sample"] for _, m in msgs["/decoded"]]
    assert samples and all(s % 4 == 0 for s in samples)
    assert np.all(np.diff(samples) == 4)
    meta = channels["/forces"]["metadata"]
    assert (meta["sample_rate_hz"], meta["rate_hz"], meta["decimation"]) == ("1000", "250", "4")
    assert stats.messages_out["/decoded"] == len(samples)


def test_bad_input_is_one_line(daemon_recordings: RecordingFactory, tmp_path: Path,
                               capsys: pytest.CaptureFixture[str]) -> None:
    src = daemon_recordings.get()

    def export(*args: str) -> tuple[int, str]:
        code = main(["export", *args, "--quiet"])
        return code, capsys.readouterr().err

    out = tmp_path / "out.mcap"
    code, err = export(str(tmp_path / "absent.mcap"), "-o", str(out), "--foxglove")
    assert code == 2 and "absent.mcap: no such file" in err and not out.exists()
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("not a recording\n")
    code, err = export(str(not_mcap), "-o", str(out), "--foxglove")
    assert code == 2 and "notes.mcap" in err and len(err.strip().splitlines()) == 1
    out.write_bytes(b"keep me")
    code, err = export(str(src), "-o", str(out), "--foxglove")
    assert code == 2 and "exists (give --force" in err and out.read_bytes() == b"keep me"
    code, err = export(str(src), "-o", str(tmp_path / "x.mcap"))
    assert code == 2 and "--foxglove" in err
    code, err = export(str(src), "-o", str(tmp_path / "nodir" / "x.mcap"), "--foxglove")
    assert code == 2 and "no such folder" in err


def test_the_docs_config_block_loads_and_their_commands_parse() -> None:
    import re
    import shlex
    import tomllib

    from config.daemon import from_dict
    from sixaxis.cli import build_parser

    text = (ROOT / "docs" / "foxglove.md").read_text()
    blocks = re.findall(r"```(\w+)\n(.*?)```", text, re.S)
    tomls = [body for lang, body in blocks if lang == "toml"]
    assert len(tomls) == 1
    cfg = from_dict(tomllib.loads(tomls[0]), "docs/foxglove.md")
    assert cfg.foxglove.enabled and (cfg.foxglove.host, cfg.foxglove.port) == ("127.0.0.1", 8765)
    commands = [line for lang, body in blocks if lang == "sh" for line in body.splitlines()
                if line.startswith("sixaxis ")]
    assert {c.split()[1] for c in commands} == {"foxglove", "export"}
    for line in commands:
        build_parser().parse_args(shlex.split(line)[1:])  # exits (fails) on a bad option
