"""Trained-model artifacts: plain numpy .npz files with a JSON header, loaded without pickle.

Layout of an artifact `NAME.npz`:

- `header`: a 0-d unicode array holding JSON: kind (koopman | contact | stgcn), version (the artifact
  format of that kind), skeleton_hash (pipeline.core.skeleton.skeleton_hash() at training time),
  config_hash (of the training config), plus kind-specific fields;
- the model's arrays, plain float/int arrays only.

Torch models (the ST-GCN) keep their state_dict twice: as arrays in the .npz, which is what inference
reads (numpy, without importing torch), and next to it in `NAME.pt` (`state_dict_path`) for torch, saved
with torch.save and read back with `torch.load(..., weights_only=True)`. torch is the `train` extra
(TRAIN_EXTRA): only training and the .pt need it (`import_torch`).

Writing is deterministic (fixed zip timestamps, sorted members) and atomic (a temporary file renamed
into place), so the same training config gives byte-identical files and a crash leaves no half file.
Loading checks kind, version, skeleton and that every float array is finite, and fails with one InputError naming the file.
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

from pipeline.core.errors import InputError, MissingExtraError, atomic_file, regular_file
from pipeline.core.skeleton import skeleton_hash

MODELS_DIR = Path(__file__).resolve().parent / "models"
"""Where the shipped artifacts live (package data)."""
HEADER_KEY = "header"
TRAIN_EXTRA = "pip install 'koopgait[train]'"
"""How to install torch, which only training needs."""
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)


class ArtifactError(InputError):
    """An artifact file is missing, malformed, or of another kind, version or skeleton."""


@dataclass(frozen=True)
class Artifact:
    """A loaded artifact: its header (JSON fields) and arrays."""

    path: Path
    header: dict
    arrays: dict[str, np.ndarray]

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.arrays[name]
        except KeyError:
            raise ArtifactError(self.path, f"array {name!r} missing; found {', '.join(sorted(self.arrays))}") from None

    def field(self, name: str, kind: type):
        """Header field `name`, checked to be a `kind` (int also counts as float; lists for tuples)."""
        value = self.header.get(name)
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
            raise ArtifactError(self.path, f"header field {name!r} is {value!r}; expected a {kind.__name__}")
        return value


def _atomic_write(path: Path, write) -> None:
    with atomic_file(path, "wb") as f:
        write(f)


def save_artifact(path: str | Path, kind: str, version: int, config_hash: str, arrays: Mapping[str, np.ndarray],
                  **fields) -> Path:
    """Write `arrays` and a header (kind, version, skeleton hash, config hash, `fields`) to `path` (.npz).

    `fields` must be JSON-serialisable. Returns the path written.
    """
    path = Path(path)
    header = {"kind": kind, "version": int(version), "skeleton_hash": skeleton_hash(),
              "config_hash": config_hash, **fields}
    members = {HEADER_KEY: np.array(json.dumps(header, sort_keys=True))}
    for name, value in arrays.items():
        value = np.asarray(value)
        if value.dtype.hasobject:
            raise TypeError(f"save_artifact: array {name!r} holds Python objects; artifacts are plain arrays")
        members[name] = value

    def write(f) -> None:
        with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_DEFLATED) as archive:
            for name in sorted(members):
                buffer = io.BytesIO()
                np.lib.format.write_array(buffer, members[name], allow_pickle=False)
                info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_TIME)
                info.compress_type = zipfile.ZIP_DEFLATED
                info.external_attr = 0o644 << 16
                archive.writestr(info, buffer.getvalue())

    _atomic_write(path, write)
    return path


def load_artifact(path: str | Path, kind: str, version: int) -> Artifact:
    """Read an artifact of `kind` written in format `version` for this skeleton; ArtifactError otherwise."""
    path = Path(path)
    regular_file(path, ArtifactError, f"{kind} model not found")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
        raise ArtifactError(path, f"not a koopgait model file (.npz) ({exc})") from None
    if HEADER_KEY not in arrays:
        raise ArtifactError(path, "not a koopgait model file: no header")
    try:
        header = json.loads(str(arrays.pop(HEADER_KEY)))
    except json.JSONDecodeError:
        raise ArtifactError(path, "not a koopgait model file: the header is not JSON") from None
    if not isinstance(header, dict):
        raise ArtifactError(path, "not a koopgait model file: the header is not a mapping")
    if header.get("kind") != kind:
        raise ArtifactError(path, f"holds a {header.get('kind')!r} model; expected a {kind!r} model")
    if header.get("version") != version:
        raise ArtifactError(path, f"{kind} model format version {header.get('version')!r}; this koopgait reads "
                                  f"version {version}: retrain it with this koopgait (koopgait train)")
    if header.get("skeleton_hash") != skeleton_hash():
        raise ArtifactError(path, f"{kind} model trained for skeleton {header.get('skeleton_hash')!r}; this "
                                  f"koopgait's skeleton is {skeleton_hash()!r}: retrain it (koopgait train)")
    _check_finite(path, "array", {name: a for name, a in arrays.items() if np.issubdtype(a.dtype, np.inexact)},
                  lambda a: bool(np.isfinite(a).all()))
    artifact = Artifact(path, header, arrays)
    artifact.field("config_hash", str)
    return artifact


def _check_finite(path: Path, what: str, values: Mapping, finite) -> None:
    """Refuse a model whose `values` (name -> array or tensor) hold NaN or Inf: it would poison every estimate."""
    bad = next((name for name, value in values.items() if not finite(value)), None)
    if bad is not None:
        raise ArtifactError(path, f"{what} {bad!r} holds NaN or Inf; a model needs finite numbers: retrain it "
                                  "(koopgait train)")


# --------------------------------------------------------------------------------------------------
# torch models (ST-GCN): header .npz + state_dict .pt


def import_torch(what: str):
    """The torch module; MissingExtraError saying how to install it when it does not import (`what` needs it)."""
    try:
        import torch
    except ImportError as exc:
        reason = "is not installed" if exc.name == "torch" else f"does not import ({exc})"
        raise MissingExtraError(f"{what} needs torch, which {reason}: {TRAIN_EXTRA}") from None
    return torch


def state_dict_path(path: str | Path) -> Path:
    """The torch weights file that belongs to the artifact header `path` (NAME.npz -> NAME.pt)."""
    return Path(path).with_suffix(".pt")


def save_torch_artifact(path: str | Path, kind: str, version: int, config_hash: str, state_dict: Mapping,
                        arrays: Mapping[str, np.ndarray] | None = None, **fields) -> Path:
    """Write the header artifact `path` (.npz, with `arrays`) and the state_dict beside it (.pt)."""
    torch = import_torch(f"writing {state_dict_path(path).name}")
    path = Path(path)
    _atomic_write(state_dict_path(path), lambda f: torch.save(dict(state_dict), f))
    return save_artifact(path, kind, version, config_hash, arrays or {}, weights=state_dict_path(path).name, **fields)


def load_torch_artifact(path: str | Path, kind: str, version: int) -> tuple[Artifact, dict]:
    """The header artifact and its state_dict (tensors on the CPU), loaded with weights_only=True."""
    import pickle

    torch = import_torch(f"reading {state_dict_path(path).name}")
    artifact = load_artifact(path, kind, version)
    weights = state_dict_path(artifact.path)
    regular_file(weights, ArtifactError, f"{kind} weights not found (they belong to {artifact.path.name})")
    try:
        state = torch.load(weights, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError) as exc:
        raise ArtifactError(weights, f"not a torch state_dict that loads with weights_only=True ({exc})") from None
    if not isinstance(state, dict):
        raise ArtifactError(weights, f"holds a {type(state).__name__}; expected a state_dict")
    _check_finite(weights, "tensor", {name: t for name, t in state.items()
                                      if isinstance(t, torch.Tensor) and (t.is_floating_point() or t.is_complex())},
                  lambda t: bool(torch.isfinite(t).all()))
    return artifact, state
