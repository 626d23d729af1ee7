"""The work folder bench_faults.py, bench_methods.py and bench_sensors.py share (--keep DIR): each simulated
recording is made once, each perception once, and every method or IMU set is fused from that one artifact.

    DIR/{test}-p{participant}/clean/        the simulated recording
    DIR/{test}-p{participant}/clean.json    what it was simulated with (test, participant, seed, simulator config)
    DIR/{test}-p{participant}/perception/   its perception stage, with the built-in config
    DIR/{test}-p{participant}/<run>/        a fused run from that perception (fuse)

A recording already there is reused only when clean.json matches; one simulated otherwise (another seed,
another camera: bench_faults.py --resolution half) stops the benchmark rather than be scored as this one.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Sequence

from pipeline.core.config import SimulatorConfig, config_hash, load_config
from pipeline.outputs.evaluate import Samples, samples
from pipeline.core.records import Recording
from pipeline.run import process_recording
from pipeline.core.stages import StageArtifact, load_stage

PERCEPTION = "stages/perception.npz"


def simulated(work: Path, test: str, participant: int, seed: int, simulator: SimulatorConfig | None = None) -> Path:
    """DIR/{test}-p{participant}/clean, simulated with `simulator` (default: the built-in config's) unless a
    recording of the same test, participant, seed and simulator config is there."""
    from pipeline import __version__
    from pipeline.simulator.recorder import simulate_recording

    simulator = simulator or load_config().simulator
    clean = work / f"{test}-p{participant}" / "clean"
    marker = clean.parent / "clean.json"
    key = {"test": test, "participant": participant, "seed": seed, "simulator_config": config_hash(simulator),
           "koopgait_version": __version__}
    if (clean / "recording.yaml").is_file():
        if not marker.is_file() or json.loads(marker.read_text()) != key:
            raise SystemExit(f"bench: {clean} was simulated with another seed or simulator config (see "
                             f"{marker.name}); remove it or choose another --keep folder")
        return clean
    simulate_recording(clean, test, participant, seed, simulator)
    marker.write_text(json.dumps(key, indent=2) + "\n")
    return clean


def cached_perception(work: Path, test: str, participant: int, seed: int, simulator: SimulatorConfig | None = None,
                      overrides: Sequence[str] = (), name: str = "perception") -> tuple[Path, Path]:
    """(the simulated recording, the folder `name` beside it with its perception artifact), each made unless
    already there; `simulator` as for `simulated`, `overrides` of the perception config (a scaled noise
    model)."""
    clean = simulated(work, test, participant, seed, simulator)
    base = clean.parent / name
    config = load_config(None, overrides)
    if not ((base / PERCEPTION).is_file()
            and load_stage(base, "perception").header.get("config_hash") == config_hash(config.perception)):
        process_recording(clean, base, config, to_stage="perception")
    return clean, base


def fuse(clean: Path, perception: Path, out: Path, overrides: Sequence[str]) -> tuple[StageArtifact, float]:
    """init and graph into `out` from the perception artifact in `perception`, with the built-in config and
    `overrides`: the graph artifact and the seconds of init + graph."""
    (out / "stages").mkdir(parents=True, exist_ok=True)
    shutil.copy(perception / PERCEPTION, out / PERCEPTION)
    start = time.perf_counter()
    process_recording(clean, out, load_config(None, overrides), from_stage="init", to_stage="graph",
                      overwrite=True)  # the copied artifact is not in OUT's manifest
    return load_stage(out, "graph"), time.perf_counter() - start


def graph_samples(graph: StageArtifact, recording: Recording) -> Samples:
    """pipeline.outputs.evaluate samples of a graph artifact's skeleton against the recording's truth."""
    return samples(graph.arrays["t_s"], graph.arrays["joints_m"], recording.truth.joints, recording.meta.camera_pose)
