"""The daemon's configuration file: defaults, round trip, and every error at once."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from config import daemon
from config.daemon import ConfigError

EXAMPLE = Path(__file__).resolve().parents[1] / "config" / "examples" / "daemon.toml"


def test_defaults_run_on_the_simulator() -> None:
    cfg = daemon.load(None)
    assert cfg.acquire.daq.startswith("sim://")
    assert cfg.acquire.endpoint != cfg.decoder.endpoint
    assert cfg.acquire.endpoint.startswith("tcp://127.0.0.1:")


def test_example_file_is_valid_and_matches_defaults() -> None:
    cfg = daemon.load(EXAMPLE)
    defaults = daemon.load(None)
    for section in ("sensor", "acquire", "decoder", "recorder", "bus", "service", "foxglove"):
        assert getattr(cfg, section) == getattr(defaults, section), section


def test_to_toml_round_trips(tmp_path: Path) -> None:
    cfg = daemon.load(EXAMPLE)
    cfg.decoder.leak_hz = 0.05
    cfg.sensor.gravity = [0.0, 0.0, -9.81]
    text = cfg.to_toml()
    again = daemon.from_dict(tomllib.loads(text), "again")
    assert again.decoder == cfg.decoder
    assert again.sensor == cfg.sensor


def test_all_errors_reported_at_once_with_file_key_type_and_value(tmp_path: Path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(
        "[acquire]\n"
        "daq = 5\n"
        "imu = 'serial:///dev/ttyUSB0'\n"
        "colour = 'red'\n"
        "[decoder]\n"
        "leak_hz = 'fast'\n"
        "[recorder]\n"
        "enabled = 1\n"
        "[sensor]\n"
        "gravity = [1, 2]\n"
        "[nonsense]\n"
        "x = 1\n"
    )
    with pytest.raises(ConfigError) as info:
        daemon.load(p)
    msg = str(info.value)
    assert str(p) in msg
    problems = info.value.problems
    assert len(problems) == 6, problems
    assert any(s.startswith("acquire.daq: expected a string, got 5") for s in problems)
    assert any(s.startswith("acquire.colour: unknown key") for s in problems)
    assert any(s.startswith("decoder.leak_hz: expected a number, got 'fast'") for s in problems)
    assert any(s.startswith("recorder.enabled: expected a boolean") and "1" in s for s in problems)
    assert any(s.startswith("sensor.gravity: expected a list of 3 numbers") for s in problems)
    assert any(s.startswith("nonsense: unknown section") for s in problems)


def test_semantic_errors(tmp_path: Path) -> None:
    data = {
        "decoder": {"method": "magic", "view_rate_hz": 500.0, "endpoint": "tcp://127.0.0.1:5600"},
        "recorder": {"rotate_mb": 0},
        "acquire": {"daq": "Dev1/ai0:11"},
    }
    with pytest.raises(ConfigError) as info:
        daemon.from_dict(data, "x.toml")
    text = "\n".join(info.value.problems)
    assert "decoder.method: expected 'default' or 'paper', got 'magic'" in text
    assert "decoder.view_rate_hz" in text and "500.0" in text
    assert "recorder.rotate_mb: expected a number > 0, got 0.0" in text
    assert "acquire.daq: expected a source URL" in text and "'Dev1/ai0:11'" in text
    assert "decoder.endpoint: must differ from acquire.endpoint" in text


def test_bool_is_not_a_number() -> None:
    with pytest.raises(ConfigError) as info:
        daemon.from_dict({"decoder": {"leak_hz": True}})
    assert info.value.problems == ["decoder.leak_hz: expected a number, got True"]


def test_unreadable_and_invalid_toml(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read the file"):
        daemon.load(tmp_path / "missing.toml")
    bad = tmp_path / "broken.toml"
    bad.write_text("[acquire\n")
    with pytest.raises(ConfigError, match="not valid TOML") as info:
        daemon.load(bad)
    assert str(bad) in str(info.value)


def test_whole_numbers() -> None:
    assert daemon.from_dict({"acquire": {"wait_subscribers": 2}}).acquire.wait_subscribers == 2
    with pytest.raises(ConfigError) as info:
        daemon.from_dict({"acquire": {"wait_subscribers": 1.5}}, "w.toml")
    assert info.value.problems == [
        "acquire.wait_subscribers: expected a whole number >= 0, got 1.5"]
    with pytest.raises(ConfigError):
        daemon.from_dict({"acquire": {"wait_subscribers": -1}})


def test_decoder_imu_model_tunes_the_fused_filter() -> None:
    """decoder.imu_model picks the filter's IMU tuning; its gyro range unless given."""
    import decoder
    from config.daemon import ConfigError, from_dict
    from sixaxis.decode import DecodeService

    cfg = from_dict({"decoder": {"imu_model": "wt901"}})
    assert DecodeService(cfg).attitude_config == decoder.AttitudeConfig.wt901()
    cfg = from_dict({"decoder": {"imu_model": "wt901", "imu_gyro_range_dps": 500.0}})
    assert DecodeService(cfg).attitude_config.gyro_range_dps == 500.0
    assert DecodeService(from_dict({})).attitude_config == decoder.AttitudeConfig()
    try:
        from_dict({"decoder": {"imu_model": "bno055", "imu_gyro_range_dps": -1.0}}, "x.toml")
    except ConfigError as e:
        assert any("decoder.imu_model" in p and "'bno055'" in p for p in e.problems)
        assert any("decoder.imu_gyro_range_dps" in p for p in e.problems)
    else:
        raise AssertionError("accepted an unknown decoder.imu_model")
