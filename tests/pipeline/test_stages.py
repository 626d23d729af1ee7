import numpy as np
import pytest

from pipeline.core.errors import InputError
from pipeline.core.stages import load_stage, save_stage, stage_path


def test_round_trip_keeps_arrays_and_header(tmp_path):
    arrays = {"depth_m": np.arange(14.0).reshape(2, 7), "valid": np.ones((2, 7), bool)}
    path = save_stage(tmp_path, "perception", arrays, "abc123", "rec-1", {"frames": 2})
    assert path == tmp_path / "stages" / "perception.npz"
    art = load_stage(tmp_path, "perception")
    assert art.header["config_hash"] == "abc123" and art.header["frames"] == 2
    assert art.header["recording_id"] == "rec-1"
    for k, v in arrays.items():
        np.testing.assert_array_equal(art.arrays[k], v)
    assert [p.name for p in (tmp_path / "stages").iterdir()] == ["perception.npz"]  # no temp files left


def test_missing_corrupt_and_mismatched_artifacts(tmp_path):
    with pytest.raises(InputError, match="no perception artifact"):
        load_stage(tmp_path, "perception")
    path = stage_path(tmp_path, "init")
    path.parent.mkdir(parents=True)
    path.write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(InputError, match="not a readable stage artifact"):
        load_stage(tmp_path, "init")
    np.savez(path, x=np.zeros(3))
    with pytest.raises(InputError, match="no header"):
        load_stage(tmp_path, "init")
    save_stage(tmp_path, "graph", {"x": np.zeros(2)}, "h", "r")
    (tmp_path / "stages" / "graph.npz").rename(path)
    with pytest.raises(InputError, match="holds stage 'graph', expected 'init'"):
        load_stage(tmp_path, "init")
    with pytest.raises(ValueError, match="unknown stage"):
        stage_path(tmp_path, "nope")


def test_failed_write_leaves_the_previous_artifact(tmp_path):
    save_stage(tmp_path, "init", {"x": np.zeros(2)}, "h1", "r")

    class Boom:
        def __array__(self, *a, **k):
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        save_stage(tmp_path, "init", {"x": Boom()}, "h2", "r")
    assert load_stage(tmp_path, "init").header["config_hash"] == "h1"
    assert [p.name for p in (tmp_path / "stages").iterdir()] == ["init.npz"]
