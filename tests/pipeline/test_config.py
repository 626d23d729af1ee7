import pytest
import yaml

from pipeline.config import DEFAULT_CONFIG, Config, config_hash, config_to_dict, config_yaml, load_config, save_config
from pipeline.errors import ConfigError


def test_default_yaml_is_the_builtin_defaults_written_out():
    assert load_config() == Config()
    assert DEFAULT_CONFIG.read_text() == config_yaml(Config())  # regenerate: koopgait config --builtin


def test_override_and_round_trip(tmp_path):
    cfg = load_config(None, ["simulator.camera.subpixel_px=0.1", "simulator.gait.speed_m_s=[0.6, 0.9]"])
    assert cfg.simulator.camera.subpixel_px == 0.1
    assert cfg.simulator.gait.speed_m_s == (0.6, 0.9)
    path = tmp_path / "resolved.yaml"
    save_config(cfg, path)
    assert load_config(path) == cfg
    assert config_hash(cfg) != config_hash(Config())


@pytest.mark.parametrize("text, message", [
    ("simulator:\n  camera:\n    max_depth: 3\n", "unknown key simulator.camera.max_depth; valid keys here: width_px"),
    ("simulator:\n  camera:\n    fx_px: fast\n", "simulator.camera.fx_px: expected a number, found 'fast'"),
    ("simulator:\n  camera:\n    width_px: 84.5\n", "expected an integer"),
    ("simulator:\n  gait:\n    speed_m_s: [1]\n", "expected 2 values, found 1"),
    ("simulator: [1, 2]\n", "simulator: expected a mapping"),
    ("- a\n- b\n", "the top level must be a mapping"),
    ("simulator: {camera: [}\n", "not valid YAML"),
])
def test_bad_config_files_name_file_and_problem(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert message in str(info.value)
    assert str(path) in str(info.value)


def test_missing_file_and_bad_override(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "none.yaml")
    with pytest.raises(ConfigError, match="not of the form"):
        load_config(None, ["simulator.camera.fx_px"])
    with pytest.raises(ConfigError, match="unknown key simulator.camera.fxx"):
        load_config(None, ["simulator.camera.fxx=3"])


def test_config_dict_is_plain_yaml():
    text = yaml.safe_dump(config_to_dict(Config()))
    assert "!!python" not in text
