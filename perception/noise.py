"""The depth noise model sigma(z) = a + b z + c z^2 (DESIGN.md "Factor graph", "Sensor numbers").

sigma_m(z) is the single-pixel RMS depth error along the optical axis at depth z. A stereo camera's
error grows as z^2 (noise in disparity); a and b absorb a constant floor and a linear term of a real
camera. The default for a D435 at 848x480 lives in configs/depth_noise.yaml; `koopgait calibrate-depth`
fits a camera's own model from frames of a flat wall (perception/calibrate.py).

The YAML is strict: keys a_m, b, c_per_m (required), range_m and source (optional), nothing else.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from pipeline.core.config import CONFIGS_DIR
from pipeline.core.errors import ConfigError, atomic_file, finite_number, load_yaml, quote

DEFAULT_NOISE_MODEL = CONFIGS_DIR / "depth_noise.yaml"
"""The packaged D435 (848x480) model."""
PACKAGED_FX_PX = 424.0
"""Focal length (px) of the camera the packaged model was calibrated for (the simulator's D435 at 848x480)."""

_REQUIRED = ("a_m", "b", "c_per_m")
_OPTIONAL = ("range_m", "source")


@dataclass(frozen=True)
class DepthNoiseModel:
    """Single-pixel depth noise sigma_m(z) = a_m + b z + c_per_m z^2 (metres), all coefficients >= 0."""

    a_m: float
    """Constant term (m)."""
    b: float
    """Linear term (m per m, dimensionless)."""
    c_per_m: float
    """Quadratic term (1/m); a D435 at 848x480 has about 0.0038."""
    range_m: tuple[float, float] | None = None
    """Depth span the model was calibrated over (m); None where unknown. Beyond it, it extrapolates."""
    source: str = ""
    """Where the numbers come from (camera, resolution, calibration frames)."""

    def __post_init__(self):
        problem = _problem(self.a_m, self.b, self.c_per_m, self.range_m)
        if problem:
            raise ValueError(f"DepthNoiseModel: {problem}")

    def sigma_m(self, z_m: float | np.ndarray) -> float | np.ndarray:
        """RMS depth error (m) at depth z (m), shape of z; NaN where z is not a positive number."""
        z = np.asarray(z_m, dtype=float)
        with np.errstate(invalid="ignore"):
            sigma = np.where(z > 0, self.a_m + self.b * z + self.c_per_m * z * z, np.nan)
        return float(sigma) if sigma.ndim == 0 else sigma

    def for_focal_length(self, fx_px: float, calibrated_fx_px: float = PACKAGED_FX_PX) -> DepthNoiseModel:
        """The model for the same stereo camera at another resolution: disparity noise in pixels stays,
        so sigma_z scales as 1 / fx (a model calibrated at fx 424 px, used at fx 106 px: 4 times larger)."""
        factor = calibrated_fx_px / fx_px
        return DepthNoiseModel(factor * self.a_m, factor * self.b, factor * self.c_per_m, self.range_m,
                               f"{self.source} (scaled from fx {calibrated_fx_px:g} px to {fx_px:g} px)")


def _problem(a_m, b, c_per_m, range_m) -> str | None:
    """Why these numbers are not a noise model, or None."""
    values = {"a_m": a_m, "b": b, "c_per_m": c_per_m}
    for name, value in values.items():
        if finite_number(value) is None:
            return f"{name} must be a finite number, found {quote(value)}"
        if value < 0:
            return f"{name} must be >= 0 (noise never shrinks with distance), found {quote(value)}"
    if a_m == b == c_per_m == 0:
        return "a_m, b and c_per_m are all zero (a noise-free camera)"
    if range_m is not None:
        ok = (isinstance(range_m, (list, tuple)) and len(range_m) == 2
              and all(finite_number(v) is not None for v in range_m) and 0 <= range_m[0] < range_m[1])
        if not ok:
            return f"range_m must be two increasing depths in metres [near, far], found {quote(range_m)}"
    return None


def load_noise_model(path: str | Path | None = None) -> DepthNoiseModel:
    """Read a noise model YAML (default: configs/depth_noise.yaml); unknown or missing keys are errors."""
    path = Path(path) if path else DEFAULT_NOISE_MODEL
    data = load_yaml(path, ConfigError, "depth noise model not found")
    expected = f"keys {', '.join(_REQUIRED)} (and optionally {', '.join(_OPTIONAL)})"
    if not isinstance(data, dict):
        raise ConfigError(path, f"expected a mapping with {expected}, found {type(data).__name__}")
    unknown = sorted(set(data) - set(_REQUIRED) - set(_OPTIONAL), key=str)
    if unknown:
        raise ConfigError(path, f"unknown key {quote(unknown[0])}; valid keys: {', '.join(_REQUIRED + _OPTIONAL)}")
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise ConfigError(path, f"missing key {missing[0]!r}; expected {expected}")
    range_m = data.get("range_m")
    problem = _problem(data["a_m"], data["b"], data["c_per_m"], range_m)
    if problem:
        raise ConfigError(path, problem)
    source = data.get("source", "")
    if not isinstance(source, str):
        raise ConfigError(path, f"source must be text, found {quote(source)}")
    return DepthNoiseModel(float(data["a_m"]), float(data["b"]), float(data["c_per_m"]),
                           None if range_m is None else (float(range_m[0]), float(range_m[1])), source)


def save_noise_model(model: DepthNoiseModel, path: str | Path) -> None:
    """Write `model` as YAML (through a temporary file and a rename, so a crash leaves no half file)."""
    path = Path(path)
    data: dict = {"a_m": float(model.a_m), "b": float(model.b), "c_per_m": float(model.c_per_m)}
    if model.range_m is not None:
        data["range_m"] = [float(v) for v in model.range_m]
    if model.source:
        data["source"] = model.source
    text = ("# koopgait depth noise model: single-pixel RMS depth error along the optical axis,\n"
            "# sigma_m(z) = a_m + b z + c_per_m z^2 (z and sigma in metres).\n" + yaml.safe_dump(data, sort_keys=False))
    if not path.parent.is_dir():
        raise ConfigError(path, f"folder {path.parent} does not exist")
    with atomic_file(path) as f:
        f.write(text)
