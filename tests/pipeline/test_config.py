import dataclasses
import typing
from pathlib import Path

import pytest
import yaml

from pipeline.core.config import DEFAULT_CONFIG, Config, Range, config_hash, config_to_dict, config_yaml, load_config, save_config
from pipeline.core.errors import ConfigError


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


def test_exponent_without_a_dot_is_a_number(tmp_path):
    """PyYAML (YAML 1.1) reads 1e-6 as a string; a user means the number, in a file or with --set."""
    assert yaml.safe_load("x: 1e-6")["x"] == "1e-6"
    cfg = load_config(None, ["fusion.graph.relative_tolerance=1e-6", "fusion.graph.huber_k=2E+0"])
    assert cfg.fusion.graph.relative_tolerance == 1e-6 and cfg.fusion.graph.huber_k == 2.0
    path = tmp_path / "exp.yaml"
    path.write_text("perception:\n  depth:\n    voxel_size_m: 5e-3\n")
    assert load_config(path).perception.depth.voxel_size_m == 0.005
    with pytest.raises(ConfigError, match="expected a finite number, found '1e999'"):
        load_config(None, ["fusion.graph.huber_k=1e999"])
    with pytest.raises(ConfigError, match="expected a finite number, found '1e-6x'"):
        load_config(None, ["fusion.graph.huber_k=1e-6x"])


@pytest.mark.parametrize("text, message", [
    ("simulator:\n  camera:\n    max_depth: 3\n", "unknown key simulator.camera.max_depth; valid keys here: width_px"),
    ("simulator:\n  camera:\n    fx_px: fast\n", "simulator.camera.fx_px: expected a finite number, found 'fast'"),
    ("fusion:\n  graph:\n    huber_k: .nan\n", "fusion.graph.huber_k: expected a finite number, found nan"),
    ("fusion:\n  graph:\n    huber_k: -.inf\n", "fusion.graph.huber_k: expected a finite number, found -inf"),
    ("perception:\n  depth:\n    voxel_size_m: " + "9" * 400 + "\n",
     "perception.depth.voxel_size_m: expected a finite number, found <an integer of about 400 digits>"),
    ("simulator:\n  camera:\n    width_px: 84.5\n", "expected an integer"),
    ("simulator:\n  camera:\n    width_px: " + "9" * 30 + "\n", "width_px: expected an integer (64-bit), found 9999"),
    ("simulator:\n  camera:\n    fx_px: [" + ", ".join(["x"] * 10_000) + "]\n", "found ['x', 'x', 'x', 'x', 'x', 'x', ...]"),
    ("simulator:\n  gait:\n    speed_m_s: [1]\n", "expected 2 values, found 1"),
    ("simulator: [1, 2]\n", "simulator: expected a mapping"),
    ("- a\n- b\n", "the top level must be a mapping"),
    ("simulator: {camera: [}\n", "not valid YAML"),
    ("fusion:\n  graph:\n    contact_sigma_m: 0\n", "fusion.graph.contact_sigma_m = 0: must be > 0"),
    ("fusion:\n  graph:\n    koopman_sigma_m: -0.03\n", "fusion.graph.koopman_sigma_m = -0.03: must be > 0"),
    ("fusion:\n  graph:\n    koopman_progression_sigma: -0.3\n",
     "fusion.graph.koopman_progression_sigma = -0.3: must be >= 0"),
    ("perception:\n  depth:\n    mixed_pair_overlap: -1\n", "perception.depth.mixed_pair_overlap = -1: must be >= 0"),
    ("perception:\n  depth:\n    sor_neighbors: -5\n", "perception.depth.sor_neighbors = -5: must be an integer >= 1"),
    ("perception:\n  depth:\n    max_points: -1\n", "perception.depth.max_points = -1: must be an integer >= 0"),
    ("simulator:\n  keypoints:\n    miss_probability: 1.5\n",
     "simulator.keypoints.miss_probability = 1.5: must be in [0, 1]"),
    ("simulator:\n  gait:\n    stature_m: [1.5, -1]\n", "simulator.gait.stature_m[1] = -1: must be > 0"),
    ("learning:\n  stgcn:\n    channels: [128, 0]\n", "learning.stgcn.channels[1] = 0: must be an integer >= 1"),
    ("perception:\n  depth:\n    seed: -1\n", "perception.depth.seed = -1: must be an integer in [0, 2147483647]"),
    ("fusion:\n  graph:\n    mixed_pairs: drop\n", "fusion.graph.mixed_pairs"),
    ("perception:\n  imu:\n    mapping: [[r_shank, l_shank]]\n", "perception.imu.mapping [['r_shank', 'l_shank']] "
     "is not a relabelling"),
    ("perception:\n  imu:\n    mapping: [[r_shank, l_shank], [r_shank, r_shank]]\n", "is not a relabelling"),
    ("perception:\n  imu:\n    mapping: [[r_shank, r_foot]]\n", "perception.imu.mapping[0][1]: 'r_foot' is not one of"),
    ("fusion:\n  graph:\n    sitting_min_thigh_tilt_deg: 25\n", "fusion.graph.sitting_min_thigh_tilt_deg = 25 must lie "
     "above standing_max_thigh_tilt_deg = 30"),
])
def test_bad_config_files_name_file_and_problem(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert message in str(info.value)
    assert str(path) in str(info.value)


def test_imu_mapping_pairs():
    swap = "perception.imu.mapping=[[r_shank, l_shank], [l_shank, r_shank]]"
    cfg = load_config(None, [swap, "perception.imu.fix_mapping=true"])
    assert cfg.perception.imu.mapping == (("r_shank", "l_shank"), ("l_shank", "r_shank"))
    assert cfg.perception.imu.fix_mapping and Config().perception.imu.mapping == ()
    with pytest.raises(ConfigError, match="--set: perception.imu.mapping .* is not a relabelling"):
        load_config(None, ["perception.imu.mapping=[[r_shank, l_shank], [l_thigh, r_shank]]"])


def test_still_posture_thresholds_either_off():
    for overrides in (["fusion.graph.sitting_min_thigh_tilt_deg=0"],
                      ["fusion.graph.standing_max_thigh_tilt_deg=0", "fusion.graph.sitting_min_thigh_tilt_deg=10"]):
        load_config(None, overrides)  # one rule off: no order to keep
    with pytest.raises(ConfigError, match="--set: fusion.graph.sitting_min_thigh_tilt_deg = 30 must lie above"):
        load_config(None, ["fusion.graph.sitting_min_thigh_tilt_deg=30"])


def test_missing_file_and_bad_override(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "none.yaml")
    with pytest.raises(ConfigError, match="not of the form"):
        load_config(None, ["simulator.camera.fx_px"])
    with pytest.raises(ConfigError, match="unknown key simulator.camera.fxx"):
        load_config(None, ["simulator.camera.fxx=3"])
    with pytest.raises(ConfigError, match=r"^--set: simulator.camera.fx_px=\[1: the value is not valid YAML"):
        load_config(None, ["simulator.camera.fx_px=[1"])


def test_a_bad_override_is_blamed_on_set_not_on_the_file(tmp_path):
    """The file is checked alone first: an error that appears with the overrides is theirs."""
    path = tmp_path / "good.yaml"
    path.write_text("fusion:\n  method: ekf\n")
    with pytest.raises(ConfigError) as info:
        load_config(path, ["perception.depth.nosie_model=x.yaml"])
    assert str(info.value).startswith("--set: unknown key perception.depth.nosie_model; valid keys here:")
    with pytest.raises(ConfigError, match=r"^--set: fusion.graph.huber_k: expected a finite number, found nan"):
        load_config(path, ["fusion.graph.huber_k=.nan"])
    (tmp_path / "bad.yaml").write_text("fusion:\n  methd: ekf\n")
    with pytest.raises(ConfigError, match=f"^{tmp_path / 'bad.yaml'}: unknown key fusion.methd"):
        load_config(tmp_path / "bad.yaml", ["fusion.method=ekf"])


@pytest.mark.parametrize("content, message", [
    (b"fusion:\n  method: \xff\xfe\n", "not UTF-8 text (byte 0xff at offset 18)"),
    (b"# comment\n" * 200_000, "2.0 MB; expected a small YAML file (at most 1 MB)"),
    (b"simulator: 2001-13-45\n", "not valid YAML (a value that cannot be read: month must be in 1..12)"),
    (b"[" * 10_000 + b"]" * 10_000, "not valid YAML"),
])
def test_unreadable_config_files_give_one_config_error(tmp_path, content, message):
    path = tmp_path / "bad.yaml"
    path.write_bytes(content)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(info.value).startswith(f"{path}: ") and message in str(info.value) and len(str(info.value)) < 300


def test_config_dict_is_plain_yaml():
    text = yaml.safe_dump(config_to_dict(Config()))
    assert "!!python" not in text


def _leaves(cls, prefix=""):
    """(key, annotation, default) of every leaf field of the config tree."""
    hints = typing.get_type_hints(cls, include_extras=True)
    for f in dataclasses.fields(cls):
        key, tp = f"{prefix}{f.name}", hints[f.name]
        if dataclasses.is_dataclass(tp):
            yield from _leaves(tp, key + ".")
        else:
            yield key, tp, getattr(cls(), f.name)


def _numbers(tp):
    """The scalar annotations inside `tp` (itself, or a tuple's elements) that are int or float."""
    if typing.get_origin(tp) is tuple:
        return [a for arg in typing.get_args(tp) if arg is not Ellipsis for a in _numbers(arg)]
    base = typing.get_args(tp)[0] if typing.get_origin(tp) is typing.Annotated else tp
    return [tp] if base in (int, float) else []


def test_every_numeric_field_has_a_range_holding_its_default():
    """A new numeric field without a Range fails here; so does a default outside its own range."""
    checked = 0
    for key, tp, default in _leaves(Config):
        for k, scalar in enumerate(_numbers(tp)):
            assert typing.get_origin(scalar) is typing.Annotated, f"{key}: {scalar} has no Range"
            ranges = [r for r in typing.get_args(scalar)[1:] if isinstance(r, Range)]
            assert len(ranges) == 1, f"{key}: {scalar}"
            values = default if isinstance(default, tuple) else (default,)
            assert all(ranges[0].contains(v) for v in values), (key, default, ranges[0])
            checked += 1
    assert checked >= 200


@pytest.mark.parametrize("path", [None, *sorted((Path(__file__).parents[2] / "configs" / "train").glob("*.yaml"))])
def test_shipped_configs_are_in_range(path):
    load_config(path)


def test_an_override_out_of_range_is_blamed_on_set():
    with pytest.raises(ConfigError, match=r"^--set: perception.imu.rate_hz = 0: must be > 0$"):
        load_config(None, ["perception.imu.rate_hz=0"])
    with pytest.raises(ConfigError, match=r"^--set: fusion.graph.fixed_lag_keyframes = 1: must be an integer >= 2$"):
        load_config(None, ["fusion.graph.fixed_lag_keyframes=1"])
    assert load_config(None, ["perception.depth.voxel_size_m=0"]).perception.depth.voxel_size_m == 0  # 0: none
