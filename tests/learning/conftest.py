"""Shared small data for the learning tests: a few simulated sessions, fitted in about a second."""

from dataclasses import replace

import pytest

from learning.datasets import koopman_pairs
from learning.koopman import fit_koopman
from pipeline.core.config import GaitConfig, KoopmanTrainingConfig, load_config
from pipeline.training_data import simulated_sequences

TINY_CONFIG = "configs/train/tiny.yaml"


@pytest.fixture(scope="session")
def tiny_config():
    from pathlib import Path

    return load_config(Path(__file__).resolve().parents[2] / TINY_CONFIG)


@pytest.fixture(scope="session")
def train_sequences():
    """Participants 1-2 in a 10 m walk and a sit-to-stand test (all five activities)."""
    return simulated_sequences([1, 2], ["10mwt", "5xsts"], 1, 0, GaitConfig())


@pytest.fixture(scope="session")
def held_out_sequences():
    return simulated_sequences([1001], ["10mwt", "5xsts"], 1, 0, GaitConfig())


@pytest.fixture(scope="session")
def pairs(train_sequences):
    return koopman_pairs(train_sequences)


@pytest.fixture(scope="session")
def small_koopman_config():
    return replace(KoopmanTrainingConfig(), rotations=8, rotation_step_deg=45.0)


@pytest.fixture(scope="session")
def prior(pairs, small_koopman_config):
    return fit_koopman(pairs, small_koopman_config, "test")
