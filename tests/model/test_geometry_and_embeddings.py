"""Eq. 2-3: camera geometry, back-projection, patch depth, spatio-temporal embedding."""

import math

import pytest
import torch

from atlasvla.model.config import get_preset
from atlasvla.model.geometry import (
    back_project,
    camera_extrinsics,
    is_rigid,
    patch_centres,
    patch_depth,
    project,
    scale_intrinsics,
    sensor_confidence,
)
from atlasvla.model.network import AtlasVLA


def _rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_back_projection_matches_a_hand_computed_point():
    K = torch.tensor([[[100.0, 0, 64], [0, 100.0, 64], [0, 0, 1]]])
    T = torch.eye(4)[None].clone()
    T[0, :3, 3] = torch.tensor([1.0, 2.0, 3.0])
    uv = torch.tensor([[164.0, 14.0]])  # 100 px right, 50 px up of the principal point
    p = back_project(uv, torch.tensor([[2.0]]), K, T)
    # x = (164-64)/100*2 = 2, y = (14-64)/100*2 = -1, z = 2; then + t
    assert torch.allclose(p[0, 0], torch.tensor([3.0, 1.0, 5.0]))


def test_projecting_known_points_round_trips_through_back_projection():
    g = torch.Generator().manual_seed(0)
    ee = torch.eye(4)[None].clone()
    ee[0, :3, :3] = _rot_z(0.7) @ torch.diag(torch.tensor([1.0, -1.0, -1.0]))  # camera looks down
    ee[0, :3, 3] = torch.tensor([0.5, 0.1, 0.6])
    h2e = torch.eye(4)[None].clone()
    h2e[0, :3, 3] = torch.tensor([0.05, 0.0, 0.02])
    T_ex = camera_extrinsics(ee, h2e)
    assert torch.allclose(T_ex, ee @ h2e)
    K = torch.tensor([[[110.0, 0, 64], [0, 112.0, 60], [0, 0, 1]]])
    pts = torch.cat(
        [torch.rand(1, 50, 2, generator=g) * 0.2 + torch.tensor([0.45, 0.0]), torch.rand(1, 50, 1, generator=g) * 0.1],
        -1,
    )  # on/above the table
    uv, z = project(pts, K, T_ex)
    assert (z > 0).all()
    back = back_project(uv[0], z, K, T_ex)
    assert torch.allclose(back, pts, atol=1e-5)


def test_scaling_intrinsics_keeps_pixel_centres_consistent():
    K = torch.tensor([[200.0, 0, 112], [0, 200.0, 112], [0, 0, 1]])
    K2 = scale_intrinsics(K, 128 / 224, 128 / 224)
    assert torch.allclose(K2[0, 2], torch.tensor(64.0)) and torch.allclose(K2[0, 0], torch.tensor(200 * 128 / 224))


def test_patch_centres_are_row_major_pixel_centres():
    uv = patch_centres(2, 16)
    assert uv.tolist() == [[8.0, 8.0], [24.0, 8.0], [8.0, 24.0], [24.0, 24.0]]


def test_patch_depth_ignores_zero_confidence_pixels():
    depth = torch.zeros(1, 4, 4)
    depth[0, :2, :2] = torch.tensor([[1.0, 3.0], [0.0, 0.0]])  # two valid, two missing pixels in patch 0
    conf = sensor_confidence(depth, 0.05, 5.0)
    d, c = patch_depth(depth, conf, 2)
    assert d[0, 0].item() == pytest.approx(2.0)
    assert c[0, 0].item() == pytest.approx(0.5)
    assert c[0, 1].item() == 0.0 and d[0, 1].item() == 0.0


def test_sensor_confidence_zero_outside_range_and_nonfinite():
    d = torch.tensor([[0.0, 0.01, 0.5, 10.0, float("nan"), float("inf")]])
    assert sensor_confidence(d, 0.02, 3.0).tolist() == [[0, 0, 1, 0, 0, 0]]


def test_is_rigid_rejects_scaled_and_reflected_matrices():
    T = torch.eye(4)
    T[:3, :3] = _rot_z(0.3)
    assert is_rigid(T)
    S = T.clone()
    S[:3, :3] *= 1.1
    F_ = T.clone()
    F_[:3, :3] = torch.diag(torch.tensor([1.0, 1.0, -1.0]))
    L = T.clone()
    L[3, 0] = 0.1
    assert not is_rigid(S) and not is_rigid(F_) and not is_rigid(L)


def test_spatio_temporal_embedding_depends_on_position_and_step():
    """Eq. 3 terms: E_temporal differs across steps and vanishes under the ablation."""
    torch.manual_seed(0)
    m = AtlasVLA(get_preset("tiny"))
    e = m.temporal(torch.tensor([0, 5]))
    assert e.shape == (2, 128) and not torch.allclose(e[0], e[1])
    m2 = AtlasVLA(get_preset("tiny", no_temporal_pe=True))
    assert torch.count_nonzero(m2.temporal(torch.tensor([3]))) == 0


def _block_scene(u0: int, v0: int, size: int = 64, depth_m: float = 0.5):
    img = torch.full((1, 3, size, size), 0.75)
    img[0, :, :, :] = torch.tensor([0.8, 0.72, 0.6])[:, None, None]  # a beige table
    img[0, :, v0 : v0 + 6, u0 : u0 + 6] = torch.tensor([0.9, 0.1, 0.1])[:, None, None]  # a red block
    f = size / 2 / math.tan(math.radians(30))
    K = torch.tensor([[[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]]])
    T = torch.eye(4)[None]
    T[0, :3, 3] = torch.tensor([0.4, -0.1, 0.6])
    u, v = u0 + 3.0, v0 + 3.0  # the block's centre, pixels
    centre = torch.tensor([[(u - size / 2) / f * depth_m + 0.4, (v - size / 2) / f * depth_m - 0.1, depth_m + 0.6]])
    return img, torch.full((1, size // 2, size // 2), depth_m), K, T, centre


def test_the_keypoint_stem_finds_a_coloured_block_in_3d_from_the_first_step():
    from atlasvla.model.encoders import SpatialKeypoints3D

    torch.manual_seed(0)
    stem = SpatialKeypoints3D(4, 64, 2)
    for u0, v0 in ((6, 10), (40, 44), (50, 8)):
        img, depth, K, T, centre = _block_scene(u0, v0)
        kp = stem(img, depth, K, T)  # [1, 4, 3] base frame
        assert kp.shape == (1, 4, 3)
        assert torch.linalg.norm(kp[0, 0] - centre[0]) < 0.01, (kp[0, 0], centre)  # the chroma channel
    # the stem is trained like every weight: gradients reach its conv and its chroma gain
    kp[0, 1].sum().backward()
    conv = stem.net[0]
    assert isinstance(conv, torch.nn.Conv2d) and conv.weight.grad is not None
    assert conv.weight.grad.abs().sum() > 0 and stem.chroma_gain.grad is not None


def test_tiny_has_keypoints_and_paper_and_old_configs_do_not():
    cfg = get_preset("tiny", image_size=64, world_capacity=256)
    assert cfg.keypoints > 0 and get_preset("paper").keypoints == 0
    assert AtlasVLA(cfg.replace(keypoints=0)).keypoints is None
    with pytest.raises(ValueError, match="keypoint_stride"):
        get_preset("tiny", keypoint_stride=3)
