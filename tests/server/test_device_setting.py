"""`--device`: where the served model runs, checked before anything is loaded."""

from __future__ import annotations

import pytest
import torch

from atlasvla.server.policy_loading import load_policy, resolve_device
from atlasvla.server.settings import ServerSettings


def test_auto_device_is_cpu_without_a_gpu_and_cuda_with_one():
    assert resolve_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this host has a GPU")
def test_cuda_device_without_a_gpu_is_refused_with_its_name():
    with pytest.raises(RuntimeError, match="--device cuda:1"):
        resolve_device("cuda:1")


@pytest.mark.parametrize("bad", ["gpu", "cuda:", "CPU", "cuda:x"])
def test_unknown_device_names_are_refused_by_the_settings(bad):
    with pytest.raises(ValueError, match="device"):
        ServerSettings(device=bad)


def test_preset_loads_on_the_resolved_device():
    policy = load_policy(ServerSettings(preset="tiny", device="auto"))
    assert next(policy.model.parameters()).device.type == resolve_device("auto").split(":")[0]
