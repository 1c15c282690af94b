import numpy as np
import pytest

from atlasvla.model.policy import EpisodeSpec, Observation


def make_spec(seed=0, size=128, instruction="put the red cube in the tray"):
    f = (size / 2) / np.tan(np.radians(30))
    h2e = np.eye(4)
    h2e[:3, 3] = [0.05, 0.0, 0.02]
    return EpisodeSpec(instruction, f, f, size / 2, size / 2, size, size, h2e, seed)


def make_obs(rng, t, size=128, depth=True):
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])
    pose[:3, 3] = [0.5 + 0.01 * t, 0.02 * np.sin(t), 0.35]
    d = rng.uniform(0.25, 0.4, (size, size)).astype(np.float32) if depth else None
    return Observation(rng.integers(0, 256, (size, size, 3), dtype=np.uint8), pose, float(t % 2), t, d)


@pytest.fixture
def spec_factory():
    return make_spec


@pytest.fixture
def obs_factory():
    return make_obs
