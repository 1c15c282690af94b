"""Frames to model resolution (model/preprocess.py): the filters, the intrinsics, missing depth."""

import cv2
import numpy as np
import pytest
import torch

from atlasvla.model.policy import AtlasPolicy, preprocess
from atlasvla.model.preprocess import intrinsics_matrix, preprocess_frames

from .conftest import make_obs, make_spec


def test_frames_are_resized_area_rgb_nearest_depth_and_the_intrinsics_scale_with_them():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (2, 224, 160, 3), dtype=np.uint8)  # W 160 x H 224
    depth = rng.uniform(0.2, 0.5, (2, 224, 160)).astype(np.float32)
    depth[0, :10, :10] = np.nan
    depth[1, 5, 5], depth[1, 6, 6] = np.inf, -np.inf
    K = intrinsics_matrix(150.0, 160.0, 80.0, 112.0)
    f = preprocess_frames(rgb, depth, K, 128)
    assert f.rgb.shape == (2, 128, 128, 3) and f.rgb.dtype == np.uint8
    assert f.depth is not None and f.depth.shape == (2, 128, 128) and f.depth.dtype == np.float32
    for t in range(2):
        assert np.array_equal(f.rgb[t], cv2.resize(rgb[t], (128, 128), interpolation=cv2.INTER_AREA))
        clean = np.where(np.isfinite(depth[t]), depth[t], 0.0).astype(np.float32)
        assert np.array_equal(f.depth[t], cv2.resize(clean, (128, 128), interpolation=cv2.INTER_NEAREST))
    assert np.isfinite(f.depth).all() and (f.depth[0, :5, :5] == 0).all()  # non-finite depth reads as missing
    # nearest neighbour invents no depth between two surfaces: every value is one the sensor gave (or 0)
    assert set(np.unique(f.depth)) <= set(np.unique(np.where(np.isfinite(depth), depth, 0.0)))
    expected_K = np.array([[150 * 0.8, 0, 80 * 0.8], [0, 160 * 128 / 224, 64], [0, 0, 1]])
    np.testing.assert_allclose(f.K, expected_K, rtol=1e-12)
    assert K[0, 0] == 150.0  # the caller's matrix is left alone


def test_frames_at_model_resolution_pass_through_unchanged():
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (3, 64, 64, 3), dtype=np.uint8)
    depth = rng.uniform(0.2, 0.5, (3, 64, 64)).astype(np.float32)
    K = intrinsics_matrix(55.4, 55.4, 32.0, 32.0)
    f = preprocess_frames(rgb, depth, K, 64)
    assert np.array_equal(f.rgb, rgb) and f.depth is not None and np.array_equal(f.depth, depth)
    assert np.array_equal(f.K, K)
    assert preprocess_frames(rgb, None, K, 64).depth is None
    with pytest.raises(ValueError, match="rgb must be"):
        preprocess_frames(rgb[0], None, K, 64)


def test_the_policy_batches_each_episodes_frame_through_the_shared_function():
    p = AtlasPolicy.from_preset("tiny")
    rng = np.random.default_rng(2)
    specs = [make_spec(1, size=224), make_spec(2, size=128)]
    obs = [make_obs(rng, 0, size=224), make_obs(rng, 0, size=128, depth=False)]
    b = preprocess(p.config, p.new_state(specs), obs, torch.device("cpu"))
    for i, (s, o) in enumerate(zip(specs, obs)):
        f = preprocess_frames(
            o.rgb[None], None if o.depth is None else o.depth[None], intrinsics_matrix(s.fx, s.fy, s.cx, s.cy), 128
        )
        assert torch.equal(b.image[i], torch.from_numpy(f.rgb[0]).permute(2, 0, 1).float() / 255.0)
        assert torch.equal(b.K[i], torch.from_numpy(f.K).float())
        if f.depth is None:
            assert not b.has_depth[i] and (b.depth[i] == 0).all()
        else:
            assert b.has_depth[i] and torch.equal(b.depth[i], torch.from_numpy(f.depth[0]))
