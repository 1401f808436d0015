"""Tests for controller.config and controller.config_loader: typed configs, and one clear error
(file, line, key path, expectation) for every broken file, before anything touches hardware."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from controller.config import RobotConfig, load_robot_config, load_service_config
from drivers import ConfigError


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _broken(config_dir: Path, tmp_path: Path, old: str, new: str, robot: str = "piper") -> Path:
    text = (config_dir / "robots" / f"{robot}.yaml").read_text()
    assert old in text, f"fixture text {old!r} not in {robot}.yaml"
    return _write(tmp_path, f"{robot}.yaml", text.replace(old, new, 1))


def test_shipped_configs_load(robots, service):
    for name, loaded in robots.items():
        assert isinstance(loaded.config, RobotConfig)
        assert set(loaded.arm_specs) == {"left", "right"}
        spec = loaded.arm_specs["left"]
        assert spec.n_joints == (7 if name == "realman" else 6)
        assert (spec.limits.position_min_rad < spec.limits.position_max_rad).all()
    assert service.teleop.stale_input_s == pytest.approx(0.1)


def test_piper_envelope_is_the_sdk_limits(robots):
    """The configured limits are the vendor SDK's (tighter than the URDF's on J4 and J6)."""
    lim = robots["piper"].arm_specs["left"].limits
    assert lim.position_max_rad[3] == pytest.approx(1.745)
    assert lim.position_max_rad[5] == pytest.approx(2.09439)
    assert lim.velocity_max_rad_s.max() <= 3.0
    assert lim.acceleration_max_rad_s2.max() <= 5.0


# Each case: (old text, new text, expected key path, a phrase the message must contain)
BROKEN = [
    ("velocity_rad_s: 3.0, acc", "velocity_rad_s: fast, acc", "joints.joint1.velocity_rad_s", "expected a number, got 'fast'"),
    ("robot: piper", "robot: kuka", "robot", "unknown robot 'kuka'; expected one of aloha, piper, realman"),
    ("position_rad: [0.0, 3.14]", "position_rad: [3.14, 0.0]", "joints.joint2.position_rad", "min 3.14 > max 0.0"),
    ("control_rate_hz: 200", "control_rate_hz: 200\nrate_hz: 5", "rate_hz", "unknown key (allowed keys: arms,"),
    ("gripper:\n  range_m: [0.0, 0.07]      # SDK gripper range 0..70 mm\n  velocity_m_s: 0.1\n", "", "gripper", "missing required key"),
    ("  joint3: ", "  joint9: ", "joints", "missing joint3; unknown joint9"),
    ("position_rad: [-2.6179, 2.6179]", "position_rad: [-3.0, 3.0]", "joints.joint1.position_rad", "leaves the model's range"),
    ("base_xyz_m: [0.0, 0.3, 0.0]", "base_xyz_m: [0.0, 0.3]", "arms.left.base_xyz_m[2]", "too few items"),
    ("max_iterations: 1", "max_iterations: true", "ik.max_iterations", "expected an integer, got True"),
    ("control_rate_hz: 200", "control_rate_hz: -5", "control_rate_hz", "must be greater than 0"),
    ("home_rad: [0.0, 1.4, -1.0, 0.0, 0.4, 0.0]", "home_rad: [0.0, 1.4, -1.0, 0.0, 0.4]", "home_rad", "expected 6 values, got 5"),
    ("home_rad: [0.0, 1.4, -1.0, 0.0, 0.4, 0.0]", "home_rad: [0.0, 1.4, 1.0, 0.0, 0.4, 0.0]", "home_rad[2]", "outside joint3's"),
    ("description: piper", "description: rm75b", "description", "does not fit robot 'piper'"),
    ("position_min_rad: [null, null, -2.70, null, null, null]", "position_min_rad: [null, -2.70, null]",
     "ik.position_min_rad", "expected 6 values (null: the joint's limit), got 3"),
    ("position_min_rad: [null, null, -2.70, null, null, null]", "position_min_rad: [null, null, -3.5, null, null, null]",
     "ik.position_min_rad[2]", "is outside joint3's"),
    ("position_min_rad: [null, null, -2.70, null, null, null]", "position_min_rad: [null, null, -0.5, null, null, null]",
     "ik.position_min_rad[2]", "excludes joint3's home_rad -1.0"),
    ("position_min_rad: [null, null, -2.70, null, null, null]", "position_min_rad: [null, null, .inf, null, null, null]",
     "ik.position_min_rad", "finite numbers or null"),
    ("velocity_rad_s: 3.0, acc", "velocity_rad_s: .nan, acc", "joints.joint1.velocity_rad_s", "finite"),
    # bus sections: validated by the driver's own model, located in the robot file
    ("channel: can0}", "channel: can0, bitrate: 500000}", "arms.left.bus.bitrate", "speaks only 1000000 bit/s"),
    ("channel: can1}", "chanel: can1}", "arms.right.bus.chanel", "unknown key"),
    ("{interface: socketcan, channel: can0}", "{interface: socketcan, channel: can0, speed_percent: 150}",
     "arms.left.bus.speed_percent", "must be at most 100"),
    ("driver: piper\n    bus: {interface: socketcan, channel: can0}", "driver: viperx",
     "arms.left.driver", "cannot drive a piper arm; expected one of mujoco, piper"),
    ("driver: piper\n    bus: {interface: socketcan, channel: can1}", "driver: ethercat",
     "arms.right.driver", "unknown driver 'ethercat'"),
]


@pytest.mark.parametrize(("old", "new", "key", "phrase"), BROKEN, ids=[c[2] for c in BROKEN])
def test_broken_robot_file_names_file_key_and_expectation(config_dir, tmp_path, old, new, key, phrase):
    path = _broken(config_dir, tmp_path, old, new)
    with pytest.raises(ConfigError) as info:
        load_robot_config(path)
    err = info.value
    message = str(err)
    assert str(path) in message
    assert err.key == key, message
    assert phrase in message, message
    # One message, one line: "<file>[:<line>]: <key>: <expectation>"
    assert "\n" not in message
    assert re.match(rf"^{re.escape(str(path))}(:\d+)?: ", message)


def test_error_carries_the_yaml_line(config_dir, tmp_path):
    path = _broken(config_dir, tmp_path, "position_rad: [0.0, 3.14]", "position_rad: [3.14, 0.0]")
    line = next(i for i, text in enumerate(path.read_text().splitlines(), 1) if "[3.14, 0.0]" in text)
    with pytest.raises(ConfigError, match=rf":{line}: joints\.joint2\.position_rad"):
        load_robot_config(path)


def test_not_yaml_and_missing_file(tmp_path):
    bad = _write(tmp_path, "bad.yaml", "robot: piper\narms: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_robot_config(bad)
    with pytest.raises(ConfigError, match="file not found"):
        load_robot_config(tmp_path / "absent.yaml")
    scalar = _write(tmp_path, "scalar.yaml", "42\n")
    with pytest.raises(ConfigError, match="expected a mapping at the top level"):
        load_robot_config(scalar)


def test_aloha_mounts_must_match_the_asset(config_dir, tmp_path):
    path = _broken(config_dir, tmp_path, "base_xyz_m: [-0.469, 0.5, 0.0]", "base_xyz_m: [-0.4, 0.5, 0.0]", robot="aloha")
    with pytest.raises(ConfigError, match="arms: .*cannot be re-mounted"):
        load_robot_config(path)


def test_service_file_errors_name_the_right_file(config_dir, tmp_path):
    robot = _broken(config_dir, tmp_path, "robot: piper", "robot: kuka")
    service = _write(tmp_path, "service.yaml", f"robot_config: {robot.name}\nteleop:\n  stale_input_s: 0.1\n")
    with pytest.raises(ConfigError) as info:
        load_service_config(service)
    assert str(robot) in str(info.value) and info.value.key == "robot"

    service = _write(tmp_path, "service.yaml", "robot_config: nowhere.yaml\n")
    with pytest.raises(ConfigError, match="robot_config: names .*nowhere.yaml, which does not exist"):
        load_service_config(service)

    service = _write(tmp_path, "service.yaml", f"robot_config: {robot.name}\nteleop:\n  filter:\n    max_jump_m: -1\n")
    with pytest.raises(ConfigError, match=r"teleop\.filter\.max_jump_m: must be greater than 0"):
        load_service_config(service)

    good = _write(tmp_path, "piper.yaml", (config_dir / "robots" / "piper.yaml").read_text())
    service = _write(tmp_path, "service.yaml", f"robot_config: {good.name}\nname: left bay/2\n")
    with pytest.raises(ConfigError, match=r"name: expected 1-64 letters.*one zenoh key chunk") as info:
        load_service_config(service)
    assert info.value.key == "name" and str(service) in str(info.value)


@pytest.mark.parametrize(("realtime", "key", "phrase"), [
    ("priority: 120", "loop.realtime.priority", "must be at most 99, got 120"),
    ("process_priority: 50", "loop.realtime", r"process_priority \(50\) below the loop's priority \(50\)"),
    ("process_priority: 49", "loop.realtime", r"process_priority \(49\) below the loop's priority \(50\) and its feedback"),
    ("priority: null\n    process_priority: 10", "loop.realtime", r"below the loop's priority \(None\)"),
    ("cpus: [1, 1]", "loop.realtime.cpus", r"distinct CPU numbers >= 0, got \[1, 1\]"),
])  # fmt: skip
def test_broken_realtime_settings_name_the_key(config_dir, tmp_path, realtime, key, phrase):
    good = _write(tmp_path, "piper.yaml", (config_dir / "robots" / "piper.yaml").read_text())
    service = _write(tmp_path, "service.yaml", f"robot_config: {good.name}\nloop:\n  realtime:\n    {realtime}\n")
    with pytest.raises(ConfigError, match=phrase) as info:
        load_service_config(service)
    assert info.value.key == key and str(service) in str(info.value)


def test_cli_check_config_reports_errors(config_dir, tmp_path, capsys):
    from controller.cli import main

    assert main(["check-config", str(config_dir / "service.yaml")]) == 0
    assert "OK" in capsys.readouterr().out
    path = _broken(config_dir, tmp_path, "robot: piper", "robot: kuka")
    assert main(["check-config", "--robot-file", str(path)]) == 2
    err = capsys.readouterr().err
    assert "configuration error" in err and "unknown robot 'kuka'" in err
