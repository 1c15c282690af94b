"""`atlasvla export`: the shipped copy of a checkpoint (float16, no optimizer state) with its inference
options set, and nothing that shapes the weights changed."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from atlasvla.model.checkpoint import CheckpointError, export_checkpoint, read_config  # noqa: E402
from atlasvla.model.policy import AtlasPolicy  # noqa: E402

from ..model.conftest import make_obs, make_spec  # noqa: E402


def _export(*args):
    return subprocess.run(
        [sys.executable, "-m", "atlasvla.cli", "export", *map(str, args)],
        env=dict(os.environ, OMP_NUM_THREADS="1"),
        capture_output=True,
        text=True,
        timeout=120,
    )


def _chunk(policy):
    return policy.step(policy.new_state([make_spec(seed=3)]), [make_obs(np.random.default_rng(0), 0)]).actions


def test_export_writes_the_sampling_options_and_the_copy_samples_with_them(tmp_path):
    src = AtlasPolicy.from_preset("tiny", seed=0).save(tmp_path / "src")
    (src / "train_state.pt").write_bytes(b"optimizer state stays behind")
    r = _export(src, tmp_path / "ship", "--cfg-scale", "1", "--noise-scale", "0.5", "--execute-steps", "8")
    assert r.returncode == 0, r.stderr
    assert "cfg_scale=1.0" in r.stdout and "noise_scale=0.5" in r.stdout
    ship = tmp_path / "ship"
    cfg, _ = read_config(ship)
    assert (cfg.cfg_scale, cfg.noise_scale, cfg.execute_steps) == (1.0, 0.5, 8)
    assert not (ship / "train_state.pt").exists()
    assert json.loads((ship / "config.json").read_text())["cfg_scale"] == 1.0
    # the same float16 weights exported without options, sampled with those options, give the same chunk
    plain = export_checkpoint(src, tmp_path / "plain")
    told = AtlasPolicy.from_checkpoint(plain, overrides={"cfg_scale": 1.0, "noise_scale": 0.5})
    shipped = AtlasPolicy.from_checkpoint(ship)
    assert np.array_equal(_chunk(shipped), _chunk(told))
    assert not np.array_equal(_chunk(shipped), _chunk(AtlasPolicy.from_checkpoint(plain)))


def test_export_refuses_fields_that_shape_the_weights_and_invalid_values(tmp_path):
    src = AtlasPolicy.from_preset("tiny", seed=0).save(tmp_path / "src")
    with pytest.raises(CheckpointError, match="d_model"):
        export_checkpoint(src, tmp_path / "a", sampling={"d_model": 64})
    with pytest.raises(ValueError, match="d_model"):
        AtlasPolicy.from_checkpoint(src, overrides={"d_model": 64})
    r = _export(src, tmp_path / "b", "--cfg-scale", "-1")
    assert r.returncode != 0 and "cfg_scale" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "b").exists()  # nothing written for a refused export
    with pytest.raises(CheckpointError, match="itself"):
        export_checkpoint(src, src, sampling={"cfg_scale": 1.0})
    assert read_config(src)[0].cfg_scale == 1.5  # left as it was
    r = _export(tmp_path / "missing", tmp_path / "c")
    assert r.returncode != 0 and "not a checkpoint" in r.stderr
