"""Recordings made by the daemon itself (`sixaxis run` on the simulated sensor), for
the tests of the tools that read recordings (report, calibrate, redecode, waves, export).

`RecordingFactory.get(...)` runs the whole daemon once per distinct set of arguments
and caches the file for the test session (the `daemon_recordings` fixture in conftest).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from ports import free_ports

from recording import reader


class RecordingFactory:
    def __init__(self, root: Path) -> None:
        self.root = root
        self._made: dict[tuple[str, ...], Path] = {}

    def get(self, daq: str = "sim://paper-table1?rate=1000&ac=false&noise=0.0002",
            imu: str = "sim://paper-table1?rate=200", duration_s: float = 6.0,
            decoder: str = "", calibration: str = "", sensor: str = "",
            extra: str = "") -> Path:
        """The recording of a `sixaxis run --duration duration_s` with these sources.

        `decoder` / `sensor` are extra TOML lines of those sections; `calibration` is
        the text of a calibration file for the acquisition (acquire.calibration); `extra`
        more TOML sections (e.g. a [bus] section)."""
        key = (daq, imu, str(duration_s), decoder, calibration, sensor, extra)
        if key in self._made:
            return self._made[key]
        folder = self.root / f"run{len(self._made)}"
        folder.mkdir(parents=True)
        p1, p2, p3 = free_ports(3)
        cal_line = ""
        if calibration:
            (folder / "calibration.toml").write_text(calibration)
            cal_line = f'calibration = "{folder / "calibration.toml"}"\n'
        cfg = folder / "daemon.toml"
        cfg.write_text(
            (f"[sensor]\n{sensor}\n" if sensor else "")
            + f'[acquire]\ndaq = "{daq}"\nimu = "{imu}"\n{cal_line}'
            f'endpoint = "tcp://127.0.0.1:{p1}"\n'
            f'[decoder]\nendpoint = "tcp://127.0.0.1:{p2}"\n'
            # a loaded CI machine can hold an IMU batch back: wait rather than drop it
            f"imu_wait_ms = 3000.0\nimu_gap_ms = 6000.0\n{decoder}\n"
            f'[recorder]\ndirectory = "{folder / "rec"}"\n'
            f'status_endpoint = "tcp://127.0.0.1:{p3}"\n'
            f'[service]\nstate_dir = "{folder / "state"}"\n{extra}')
        proc = subprocess.run(
            [sys.executable, "-m", "sixaxis.cli", "run", "--config", str(cfg),
             "--duration", str(duration_s)],
            capture_output=True, text=True, timeout=240 + 2 * duration_s)
        files = sorted((folder / "rec").glob("*.mcap"))
        # exit 3 is a self-check finding (e.g. an IMU sample late on a loaded machine): the
        # file is still what the daemon wrote; a file without forces or decoded samples
        # (a service not ready in time) is a failed run, said here rather than in the test
        counts = reader.info(files[0]).message_counts if len(files) == 1 else {}
        if (proc.returncode not in (0, 3) or len(files) != 1
                or not counts.get("raw/forces") or not counts.get("decoded")):
            raise RuntimeError(f"sixaxis run failed ({proc.returncode}), files {files}, "
                               f"messages {counts}:\n"
                               f"{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}")
        self._made[key] = files[0]
        return files[0]

    def without_imu(self) -> Path:
        """The default sources without the IMU, 3 s: one run for every test that needs a
        recording lacking raw/imu (the lab tools' one-line errors)."""
        return self.get(imu="", duration_s=3.0)
