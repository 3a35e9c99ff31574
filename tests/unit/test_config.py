"""edge.config: parsing, validation messages, precedence CLI > env > file > defaults."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from edge.commands import config as config_cmd
from edge.config import (
    Config,
    ConfigError,
    load_config,
    parse_set,
    parse_toml,
    resolve,
    to_toml,
)
from edge.types import SEGMENTS

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "systemd" / "kinefuse.example.toml"

FULL = "\n".join(
    [f'[imu.{s}]\nuri = "imu+serial:///dev/tty{s}"' for s in SEGMENTS]
    + ['[camera]\nuri = "cam+v4l2:///dev/video0"']
)


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "k.toml"
    p.write_text(text)
    return p


def test_example_config_is_valid_and_complete() -> None:
    cfg = load_config(EXAMPLE, env={})
    assert set(cfg.imu) == set(SEGMENTS)
    assert cfg.camera is not None and cfg.camera.uri.startswith("cam+v4l2://")
    assert cfg.imu["left_forearm"].uri.startswith("imu+serial://")
    assert cfg.fusion.enabled and cfg.recorder.video


def test_sim_config_is_valid() -> None:
    p = ROOT / "systemd" / "kinefuse.sim.toml"
    cfg = load_config(p, env={})
    assert all(c.uri.startswith("imu+sim://") for c in cfg.imu.values())
    assert cfg.camera is not None and cfg.camera.uri.startswith("cam+sim://")


def test_defaults_and_types(tmp_path: Path) -> None:
    cfg = load_config(write(tmp_path, FULL), env={})
    assert cfg.camera is not None
    assert cfg.camera.fps == 25.0 and cfg.camera.width == 720 and cfg.camera.height == 576
    assert isinstance(cfg.recorder.dir, Path)
    assert cfg.origins["camera.fps"] == "default"
    assert cfg.origins["camera.uri"] == "file"
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.recorder.video = False  # type: ignore[misc]
    with pytest.raises(TypeError):
        cfg.imu["torso"] = cfg.imu["torso"]  # type: ignore[index]
    m = cfg.subject.measurements()
    assert m.upper_arm_m == cfg.subject.upper_arm_m


def test_precedence_cli_over_env_over_file_over_default(tmp_path: Path) -> None:
    p = write(tmp_path, FULL + '\n[recorder]\ndir = "from_file"\njpeg_quality = 70\nvideo = true\n')
    env = {"KINEFUSE_RECORDER__DIR": "/env/dir", "KINEFUSE_RECORDER__JPEG_QUALITY": "60",
           "KINEFUSE_SHARED_DATA": "/not/config"}
    cfg = load_config(p, env=env, overrides={"recorder.dir": "/cli/dir"})
    assert cfg.recorder.dir == Path("/cli/dir") and cfg.origins["recorder.dir"] == "cli"
    assert cfg.recorder.jpeg_quality == 60
    assert cfg.origins["recorder.jpeg_quality"] == "env KINEFUSE_RECORDER__JPEG_QUALITY"
    assert cfg.recorder.video is True and cfg.origins["recorder.video"] == "file"
    assert cfg.recorder.segment_max_s == 600.0
    assert cfg.origins["recorder.segment_max_s"] == "default"
    # a relative path in the file is relative to the file
    cfg2 = load_config(p, env={})
    assert cfg2.recorder.dir == tmp_path / "from_file"


def test_env_sets_imu_uri_and_bool(tmp_path: Path) -> None:
    env = {"KINEFUSE_IMU__LEFT_FOREARM__URI": "imu+serial:///dev/ttyACM9",
           "KINEFUSE_RECORDER__VIDEO": "off", "KINEFUSE_CAMERA__FPS": "12.5"}
    cfg = load_config(write(tmp_path, FULL), env=env)
    assert cfg.imu["left_forearm"].uri == "imu+serial:///dev/ttyACM9"
    assert cfg.recorder.video is False
    assert cfg.camera is not None and cfg.camera.fps == 12.5


def test_errors_name_key_and_accepted_values(tmp_path: Path) -> None:
    text = FULL.replace("cam+v4l2", "cam+nope") + """
[recorder]
jpeg_quality = 150
segment_max_mbb = 3
video = "yes"
[fusion]
tracker = "kcf"
[imu.left_hand]
uri = "imu+serial:///dev/x"
[bogus]
a = 1
"""
    with pytest.raises(ConfigError) as ei:
        load_config(write(tmp_path, text), env={})
    errs = "\n".join(ei.value.errors)
    assert len(ei.value.errors) == 7, errs
    assert "recorder.jpeg_quality: 150 is out of range" in errs and "<= 100" in errs
    assert "recorder.segment_max_mbb: unknown key" in errs and "segment_max_mb" in errs
    assert "recorder.video: 'yes' is not a boolean" in errs
    assert "fusion.tracker: 'kcf'" in errs and "lsst, ivt, mil" in errs
    assert "imu.left_hand: unknown segment" in errs and "left_forearm" in errs
    assert "bogus: unknown section" in errs
    assert "camera.uri: unknown scheme 'cam+nope'" in errs and "cam+v4l2" in errs


def test_env_errors_name_the_variable(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as ei:
        load_config(write(tmp_path, FULL), env={"KINEFUSE_RECORDER__JPEG_QUALITY": "high"})
    assert "env KINEFUSE_RECORDER__JPEG_QUALITY" in str(ei.value)
    with pytest.raises(ConfigError) as ei:
        load_config(write(tmp_path, FULL), env={"KINEFUSE_RECORDER__NOPE": "1"})
    assert "recorder.nope: unknown key" in str(ei.value)
    with pytest.raises(ConfigError) as ei:
        load_config(write(tmp_path, FULL), env={"KINEFUSE_RECORDER__A__B": "1"})
    assert "KINEFUSE_RECORDER__A__B" in str(ei.value)


def test_bad_toml_missing_file_no_devices(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="line 1"):
        load_config(write(tmp_path, "[x\n"), env={})
    with pytest.raises(ConfigError, match="file not found"):
        load_config(tmp_path / "absent.toml", env={})
    with pytest.raises(ConfigError, match="no devices configured"):
        load_config(write(tmp_path, "[device]\nname = 'x'\n"), env={})
    no_torso = FULL.replace('[imu.torso]\nuri = "imu+serial:///dev/ttytorso"', "")
    with pytest.raises(ConfigError, match="missing: imu.torso"):
        load_config(write(tmp_path, no_torso), env={})


def test_fusion_needs_every_device_unless_disabled(tmp_path: Path) -> None:
    text = '[imu.torso]\nuri = "imu+serial:///dev/x"\n'
    with pytest.raises(ConfigError, match="fusion.enabled = true needs"):
        load_config(write(tmp_path, text), env={})
    cfg = load_config(write(tmp_path, text), env={}, overrides={"fusion.enabled": "false"})
    assert list(cfg.imu) == ["torso"] and cfg.camera is None
    assert cfg.device_uris() == {"torso": "imu+serial:///dev/x"}


def test_round_trip_through_toml(tmp_path: Path) -> None:
    cfg = load_config(EXAMPLE, env={})
    again = resolve(parse_toml(to_toml(cfg)), {})
    assert isinstance(again, Config)
    assert again == cfg


def test_parse_set() -> None:
    assert parse_set(["a.b=1", "c.d=x=y"]) == {"a.b": "1", "c.d": "x=y"}
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        parse_set(["nonsense"])


def test_config_check_command(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                              monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("KINEFUSE_RECORDER__DIR", "/env/logs")
    assert config_cmd.main(["config", "check"], [str(EXAMPLE)]) == 0
    out = capsys.readouterr().out
    assert 'dir = "/env/logs"  # env KINEFUSE_RECORDER__DIR' in out
    bad = write(tmp_path, FULL + "\n[camera2]\n")
    assert config_cmd.main(["config", "check"], [str(bad)]) == 1
    err = capsys.readouterr().err
    assert "camera2: unknown section" in err


def test_optional_path(tmp_path: Path) -> None:
    cfg = load_config(write(tmp_path, FULL), env={})
    assert cfg.fusion.init_file is None
    cfg = load_config(write(tmp_path, FULL + '\n[fusion]\ninit_file = "truth.npz"\n'), env={})
    assert cfg.fusion.init_file == tmp_path / "truth.npz"
    cfg = load_config(write(tmp_path, FULL + '\n[fusion]\ninit_file = "truth.npz"\n'),
                      env={"KINEFUSE_FUSION__INIT_FILE": "none"})
    assert cfg.fusion.init_file is None
    assert resolve(parse_toml(to_toml(cfg)), {}) == cfg


def test_fusion_defaults_are_the_pipelines(tmp_path: Path) -> None:
    # the config stays light (no OpenCV import), so its learn_after_calibration default is a
    # literal: it must be the pipeline's, and a set value must reach the service's pipeline
    from edge.pipeline import PipelineParams
    from edge.service.fusion import LiveFusion

    cfg = load_config(write(tmp_path, FULL), env={})
    assert cfg.fusion.learn_after_calibration == PipelineParams().learn_after_calibration
    cfg = load_config(write(tmp_path, FULL), env={},
                      overrides={"fusion.learn_after_calibration": 4})
    assert LiveFusion.from_config(cfg).pipeline.params.learn_after_calibration == 4
    with pytest.raises(ConfigError, match="learn_after_calibration"):
        load_config(write(tmp_path, FULL), env={}, overrides={"fusion.learn_after_calibration": -1})


def test_the_lens_field_of_view_reaches_the_self_calibration(tmp_path: Path) -> None:
    # camera.hfov_deg (the lens's datasheet field of view) is the self-calibration's focal
    # prior; its default (0, unknown) is the pipeline's (none), a value off the bounds is refused
    from edge.pipeline import PipelineParams
    from edge.service.fusion import LiveFusion

    cfg = load_config(write(tmp_path, FULL), env={})
    assert cfg.camera is not None and cfg.camera.hfov_deg == 0.0
    assert PipelineParams().dlt.prior.hfov_deg is None
    assert LiveFusion.from_config(cfg).pipeline.params.dlt.prior.hfov_deg is None
    cfg = load_config(write(tmp_path, FULL), env={}, overrides={"camera.hfov_deg": 92})
    assert LiveFusion.from_config(cfg).pipeline.params.dlt.prior.hfov_deg == 92.0
    cfg = load_config(write(tmp_path, FULL), env={}, overrides={"camera.hfov_deg": 0})
    assert LiveFusion.from_config(cfg).pipeline.params.dlt.prior.hfov_deg is None
    with pytest.raises(ConfigError, match="hfov_deg.*30-120"):
        load_config(write(tmp_path, FULL), env={}, overrides={"camera.hfov_deg": 20})
    with pytest.raises(ConfigError, match="hfov_deg"):
        load_config(write(tmp_path, FULL), env={}, overrides={"camera.hfov_deg": 150})


def test_skin_hands_switch(tmp_path: Path) -> None:
    # fusion.skin_hands: the skin hand cue, on by default like PipelineParams.skin
    from edge.pipeline import PipelineParams
    from edge.service.fusion import LiveFusion

    cfg = load_config(write(tmp_path, FULL), env={})
    assert cfg.fusion.skin_hands and PipelineParams().skin is not None
    assert LiveFusion.from_config(cfg).pipeline.params.skin is not None
    cfg = load_config(write(tmp_path, FULL), env={}, overrides={"fusion.skin_hands": False})
    assert LiveFusion.from_config(cfg).pipeline.params.skin is None
    with pytest.raises(ConfigError, match="skin_hands"):
        load_config(write(tmp_path, FULL), env={}, overrides={"fusion.skin_hands": "maybe"})


def test_arm_lines_switch(tmp_path: Path) -> None:
    # fusion.arm_lines: the forearm line elbow cue, on by default like PipelineParams.arm_lines
    from edge.pipeline import PipelineParams
    from edge.service.fusion import LiveFusion

    cfg = load_config(write(tmp_path, FULL), env={})
    assert cfg.fusion.arm_lines and PipelineParams().arm_lines is not None
    assert LiveFusion.from_config(cfg).pipeline.params.arm_lines is not None
    cfg = load_config(write(tmp_path, FULL), env={}, overrides={"fusion.arm_lines": False})
    assert LiveFusion.from_config(cfg).pipeline.params.arm_lines is None
    with pytest.raises(ConfigError, match="arm_lines"):
        load_config(write(tmp_path, FULL), env={}, overrides={"fusion.arm_lines": "maybe"})
