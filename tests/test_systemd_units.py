"""The systemd units: valid for systemd itself, Type=notify with a watchdog, hardened,
and running commands that the CLI accepts."""

from __future__ import annotations

import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from sixaxis.cli import build_parser

UNITS = Path(__file__).resolve().parents[1] / "systemd"
SERVICES = sorted(UNITS.glob("sixaxis-*.service"))


def _settings(path: Path) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith(("#", "[")) and "=" in line:
            key, value = line.split("=", 1)
            out.setdefault(key, []).append(value)
    return out


def test_there_is_one_unit_per_service() -> None:
    assert [p.name for p in SERVICES] == [
        "sixaxis-acquire.service", "sixaxis-decode.service", "sixaxis-foxglove.service",
        "sixaxis-record.service"]
    wants = _settings(UNITS / "sixaxis.target")["Wants"][0].split()
    # the Foxglove bridge is opt-in (no authentication in its protocol): not in the target
    assert wants == [p.name for p in SERVICES if p.name != "sixaxis-foxglove.service"]


@pytest.mark.parametrize("unit", SERVICES, ids=lambda p: p.name)
def test_notify_watchdog_and_hardening(unit: Path) -> None:
    s = _settings(unit)
    assert s["Type"] == ["notify"]
    assert int(s["WatchdogSec"][0]) > 0
    assert s["Restart"] == ["on-failure"]
    for key, value in [("NoNewPrivileges", "yes"), ("ProtectSystem", "strict"),
                       ("ProtectHome", "yes"), ("PrivateTmp", "yes")]:
        assert s[key] == [value], key
    assert s["User"] == ["sixaxis"]
    assert s["CapabilityBoundingSet"] == [""]


@pytest.mark.parametrize("unit", SERVICES, ids=lambda p: p.name)
def test_exec_start_is_a_command_the_cli_accepts(unit: Path) -> None:
    argv = shlex.split(_settings(unit)["ExecStart"][0])
    assert argv[0].endswith("/sixaxis")
    args = build_parser().parse_args(argv[1:])
    assert args.command == unit.stem.removeprefix("sixaxis-")
    assert args.config == "/etc/sixaxis/daemon.toml"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze here")
def test_systemd_analyze_verify_is_silent(tmp_path: Path) -> None:
    exe = Path(sys.executable).with_name("sixaxis")
    if not exe.exists():
        pytest.skip("the sixaxis entry point is not installed next to this python")
    for unit in [*SERVICES, UNITS / "sixaxis.target"]:
        text = unit.read_text().replace("/opt/sixaxis/.venv/bin/sixaxis", str(exe))
        (tmp_path / unit.name).write_text(text)
    names = [str(tmp_path / p.name) for p in [*SERVICES, UNITS / "sixaxis.target"]]
    proc = subprocess.run(["systemd-analyze", "verify", *names], capture_output=True,
                          text=True, timeout=60)
    # verify exits 0 on settings it ignores: any output at all is a defect in a unit
    assert proc.returncode == 0 and proc.stdout + proc.stderr == "", proc.stdout + proc.stderr


def test_subscribers_start_before_acquisition_and_stop_after_it() -> None:
    after = {p.stem: " ".join(_settings(p).get("After", [])).split() for p in SERVICES}
    assert set(after["sixaxis-acquire"]) == {"sixaxis-decode.service", "sixaxis-record.service"}
    assert after["sixaxis-decode"] == ["sixaxis-record.service"]
    assert after["sixaxis-record"] == []
    assert set(after["sixaxis-foxglove"]) == {
        "sixaxis-acquire.service", "sixaxis-decode.service", "sixaxis-record.service"}
