"""`sixaxis run` replaying as fast as it goes (`speed=0`) with `bus.lossless = true`: the
slowest service sets the pace (back-pressure) and no sample is lost on the way."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from ports import free_ports
from recordings import RecordingFactory


def test_replay_at_speed_0_through_the_whole_daemon_loses_nothing(
        tmp_path: Path, daemon_recordings: RecordingFactory) -> None:
    source = daemon_recordings.get()  # 6 s of 1 kHz data made by the daemon itself
    p1, p2, p3 = free_ports(3)
    cfg = tmp_path / "daemon.toml"
    cfg.write_text(
        f'[acquire]\ndaq = "replay://{source}?speed=0&loop=true"\nimu = ""\n'
        f'endpoint = "tcp://127.0.0.1:{p1}"\n'
        f'[decoder]\nendpoint = "tcp://127.0.0.1:{p2}"\n'
        f'[recorder]\ndirectory = "{tmp_path / "rec"}"\nstatus_endpoint = "tcp://127.0.0.1:{p3}"\n'
        f'[service]\nstate_dir = "{tmp_path / "state"}"\n'
        "[bus]\nlossless = true\n")
    duration = 6.0
    proc = subprocess.run([sys.executable, "-m", "sixaxis.cli", "run", "--config", str(cfg),
                           "--duration", str(duration), "--quiet"],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path)
    out = proc.stdout + proc.stderr
    counts = {}
    for topic in ("raw/forces", "decoded"):
        m = re.search(rf"self-check: {topic}: (\d+) samples, indices \d+\.\.\d+: (\d+) missing, "
                      rf"(\d+) duplicated, (\d+) out of order", out)
        assert m, out[-3000:]
        counts[topic] = int(m[1])
        assert (int(m[2]), int(m[3]), int(m[4])) == (0, 0, 0), m[0]
    # Far faster than real time (so the queues did fill and had to wait), and every
    # sample acquired was decoded: nothing dropped at the decoder's input.
    assert counts["raw/forces"] > 3 * duration * 1000, counts
    assert counts["decoded"] == counts["raw/forces"], counts
