"""Artifacts: deterministic bytes, and one clear error naming the file for any mismatch."""

import json

import numpy as np
import pytest

from learning.artifacts import (ArtifactError, load_artifact, load_torch_artifact, save_artifact,
                                save_torch_artifact, state_dict_path)
from learning.contact import ContactModel
from learning.koopman import KoopmanPrior
from pipeline.core.errors import InputError
from pipeline.core.skeleton import skeleton_hash


def _write_raw(path, header, **arrays):
    np.savez(path, header=np.array(json.dumps(header)), **arrays)
    return path


def _header(**changes):
    return {"kind": "koopman", "version": 1, "skeleton_hash": skeleton_hash(), "config_hash": "x", **changes}


def test_round_trip_and_deterministic_bytes(tmp_path):
    arrays = {"a": np.arange(6.0).reshape(2, 3), "b": np.int8(3), "c": np.asfortranarray(np.eye(3))}
    one = save_artifact(tmp_path / "one.npz", "thing", 4, "abc", arrays, note="hi")
    two = save_artifact(tmp_path / "two.npz", "thing", 4, "abc", arrays, note="hi")
    assert one.read_bytes() == two.read_bytes()
    loaded = load_artifact(one, "thing", 4)
    assert loaded.header == {"kind": "thing", "version": 4, "skeleton_hash": skeleton_hash(), "config_hash": "abc",
                             "note": "hi"}
    for name, value in arrays.items():
        np.testing.assert_array_equal(loaded[name], value)
        assert loaded[name].shape == np.shape(value)
    with pytest.raises(ArtifactError, match="array 'd' missing"):
        loaded["d"]
    assert not list(tmp_path.glob(".*"))  # no temporary files left behind


def test_object_arrays_are_refused(tmp_path):
    with pytest.raises(TypeError, match="Python objects"):
        save_artifact(tmp_path / "x.npz", "k", 1, "h", {"bad": np.array([{}], dtype=object)})


@pytest.mark.parametrize("header, message", [
    (_header(version=2), "koopman model format version 2; this koopgait reads version 1: retrain"),
    (_header(skeleton_hash="0123456789abcdef"), "trained for skeleton '0123456789abcdef'; this koopgait's skeleton"),
    (_header(kind="contact"), "holds a 'contact' model; expected a 'koopman' model"),
])
def test_wrong_version_skeleton_or_kind_fail_with_one_clear_error(tmp_path, header, message):
    path = _write_raw(tmp_path / "model.npz", header, K=np.zeros(3))
    for load in (lambda p: load_artifact(p, "koopman", 1), KoopmanPrior.load):
        with pytest.raises(ArtifactError) as info:
            load(path)
        assert isinstance(info.value, InputError) and info.value.path == path
        assert str(info.value).startswith(f"{path}: ") and message in str(info.value)
        assert "\n" not in str(info.value)


def test_a_contact_model_is_not_a_koopman_model(tmp_path):
    path = _write_raw(tmp_path / "c.npz", _header(kind="contact"))
    with pytest.raises(ArtifactError, match="expected a 'contact' model|holds a 'contact' model"):
        KoopmanPrior.load(path)
    with pytest.raises(ArtifactError, match="format version"):
        ContactModel.load(_write_raw(tmp_path / "c2.npz", _header(kind="contact", version=9)))


@pytest.mark.parametrize("content, message", [
    (b"t_s,x\n1,2\n", "not a koopgait model file"),
    (None, "not a koopgait model file: no header"),
])
def test_files_that_are_not_artifacts(tmp_path, content, message):
    path = tmp_path / "m.npz"
    if content is None:
        np.savez(path, K=np.zeros(2))
    else:
        path.write_bytes(content)
    with pytest.raises(ArtifactError, match=message):
        load_artifact(path, "koopman", 1)
    with pytest.raises(ArtifactError, match="koopman model not found"):
        load_artifact(tmp_path / "missing.npz", "koopman", 1)


def test_pickled_arrays_are_not_loaded(tmp_path):
    path = tmp_path / "p.npz"
    np.savez(path, header=np.array(json.dumps(_header())), K=np.array([object()], dtype=object))
    with pytest.raises(ArtifactError, match="not a koopgait model file"):
        load_artifact(path, "koopman", 1)


def test_torch_state_dict_convention(tmp_path):
    torch = pytest.importorskip("torch")
    state = {"layer.weight": torch.arange(6.0).reshape(2, 3), "layer.bias": torch.zeros(2)}
    path = save_torch_artifact(tmp_path / "stgcn.npz", "stgcn", 1, "h", state, {"classes": np.arange(5)})
    assert state_dict_path(path) == tmp_path / "stgcn.pt" and state_dict_path(path).is_file()
    artifact, loaded = load_torch_artifact(path, "stgcn", 1)
    assert artifact.header["weights"] == "stgcn.pt"
    assert set(loaded) == set(state) and torch.equal(loaded["layer.weight"], state["layer.weight"])
    # a weights file that needs pickle to load is refused by weights_only=True
    torch.save({"evil": ArtifactError}, state_dict_path(path))
    with pytest.raises(ArtifactError, match="weights_only=True"):
        load_torch_artifact(path, "stgcn", 1)
    state_dict_path(path).unlink()
    with pytest.raises(ArtifactError, match="stgcn weights not found"):
        load_torch_artifact(path, "stgcn", 1)


def test_header_fields_are_checked(tmp_path):
    header = _header()
    del header["config_hash"]
    with pytest.raises(ArtifactError, match="header field 'config_hash' is None; expected a str"):
        load_artifact(_write_raw(tmp_path / "a.npz", header), "koopman", 1)
    contact = _header(kind="contact", windows_s="0.1", lags_s=[], threshold=0.5, min_phase_s=0.1)
    with pytest.raises(ArtifactError, match="windows_s"):
        ContactModel.load(_write_raw(tmp_path / "b.npz", contact, weights=np.zeros(10), bias=np.float64(0),
                                     feature_mean=np.zeros(10), feature_scale=np.ones(10)))


def _stored_header(path):
    with np.load(path, allow_pickle=False) as data:
        return json.loads(str(data["header"]))


def test_a_shipped_model_with_a_nan_is_refused(tmp_path):
    """A copy of the shipped Koopman artifact with one NaN weight: refused at load, naming file and array."""
    from learning.artifacts import MODELS_DIR

    with np.load(MODELS_DIR / "koopman.npz", allow_pickle=False) as data:
        arrays = {name: data[name] for name in data.files}
    name = next(n for n, a in sorted(arrays.items()) if n != "header" and a.dtype.kind == "f" and a.size)
    arrays[name] = arrays[name].copy()
    arrays[name].flat[arrays[name].size // 2] = np.nan
    path = tmp_path / "koopman.npz"
    np.savez(path, **arrays)
    version = _stored_header(MODELS_DIR / "koopman.npz")["version"]
    load_artifact(MODELS_DIR / "koopman.npz", "koopman", version)  # the original loads
    with pytest.raises(ArtifactError, match=f"^{path}: array '{name}' holds NaN or Inf"):
        load_artifact(path, "koopman", version)


def test_a_state_dict_with_an_inf_is_refused(tmp_path):
    import shutil

    import torch

    from learning.artifacts import MODELS_DIR

    shutil.copy(MODELS_DIR / "stgcn.npz", tmp_path / "stgcn.npz")
    state = torch.load(MODELS_DIR / "stgcn.pt", map_location="cpu", weights_only=True)
    name = next(n for n, t in state.items() if t.is_floating_point() and t.numel())
    state[name].view(-1)[0] = float("inf")
    torch.save(state, tmp_path / "stgcn.pt")
    version = _stored_header(MODELS_DIR / "stgcn.npz")["version"]
    with pytest.raises(ArtifactError, match=f"^{tmp_path / 'stgcn.pt'}: tensor '{name}' holds NaN or Inf"):
        load_torch_artifact(tmp_path / "stgcn.npz", "stgcn", version)
