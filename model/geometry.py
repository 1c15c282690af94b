"""Camera geometry: intrinsics, wrist-camera extrinsics and patch back-projection (paper Eq. 2).

Conventions
- Camera frame: OpenCV (+x right, +y down, +z forward along the optical axis).
- Pixel (row r, col c) covers [c, c+1) x [r, r+1); its centre is at u = c + 0.5, v = r + 0.5.
  With this convention, resizing an image by a factor s scales fx, fy, cx, cy by s exactly.
- Poses are 4x4 homogeneous, metres, base frame. T_ex = psi(S_t) . T_h2e maps camera-frame points
  to the base frame: p_base = T_ex @ p_cam.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def scale_intrinsics(K: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
    """K [..., 3, 3] for an image resized by (sx, sy) -> K' [..., 3, 3]."""
    S = torch.tensor([[sx, 0.0, 0.0], [0.0, sy, 0.0], [0.0, 0.0, 1.0]], dtype=K.dtype, device=K.device)
    return S @ K


def camera_extrinsics(ee_pose: torch.Tensor, hand_to_camera: torch.Tensor) -> torch.Tensor:
    """T_ex = psi(S_t) . T_h2e (Sec. 3.2): ee_pose [B,4,4] (base <- ee), hand_to_camera [B,4,4]
    (ee <- camera) -> [B,4,4] (base <- camera)."""
    return ee_pose @ hand_to_camera


def patch_centres(
    grid: int, patch: int, dtype: torch.dtype = torch.float32, device: torch.device | None = None
) -> torch.Tensor:
    """Pixel coordinates (u, v) of the centres of a grid x grid patch layout -> [grid*grid, 2]
    in row-major token order (token i = row i // grid, col i % grid)."""
    c = (torch.arange(grid, dtype=dtype, device=device) + 0.5) * patch
    v, u = torch.meshgrid(c, c, indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1)], dim=-1)


def patch_depth(depth: torch.Tensor, conf: torch.Tensor, patch: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Patch-level depth and confidence from pixel values.

    depth [B,H,W] metres, conf [B,H,W] in [0,1] (0 where missing) ->
    (d [B,P] confidence-weighted mean depth per patch, c [B,P] mean pixel confidence per patch).
    A patch whose pixels all have zero confidence gets c = 0 (and d = 0, never used).
    """
    num = F.avg_pool2d((depth * conf).unsqueeze(1), patch).flatten(1)  # [B,P]
    den = F.avg_pool2d(conf.unsqueeze(1), patch).flatten(1)  # [B,P]
    d = torch.where(den > 0, num / den.clamp_min(1e-12), torch.zeros_like(num))
    return d, den


def back_project(uv: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, T_ex: torch.Tensor) -> torch.Tensor:
    """Eq. 2 (geometric part): lift pixels to 3D base-frame points.

    uv [P,2] or [B,P,2] pixel coordinates, depth [B,P] metres along the optical axis,
    K [B,3,3] intrinsics, T_ex [B,4,4] (base <- camera) -> P_t [B,P,3] metres, base frame.
    """
    if uv.dim() == 2:
        uv = uv.unsqueeze(0).expand(depth.shape[0], -1, -1)
    fx, fy = K[:, 0, 0, None], K[:, 1, 1, None]
    cx, cy = K[:, 0, 2, None], K[:, 1, 2, None]
    x = (uv[..., 0] - cx) / fx * depth
    y = (uv[..., 1] - cy) / fy * depth
    p_cam = torch.stack([x, y, depth], dim=-1)  # [B,P,3]
    R, t = T_ex[:, :3, :3], T_ex[:, :3, 3]
    return p_cam @ R.transpose(1, 2) + t[:, None, :]


def project(points: torch.Tensor, K: torch.Tensor, T_ex: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse of back_project: base-frame points [B,P,3] -> (uv [B,P,2] pixels, z [B,P] metres)."""
    R, t = T_ex[:, :3, :3], T_ex[:, :3, 3]
    p_cam = (points - t[:, None, :]) @ R  # R^T (p - t)
    z = p_cam[..., 2]
    u = K[:, 0, 0, None] * p_cam[..., 0] / z + K[:, 0, 2, None]
    v = K[:, 1, 1, None] * p_cam[..., 1] / z + K[:, 1, 2, None]
    return torch.stack([u, v], dim=-1), z


def sensor_confidence(depth: torch.Tensor, dmin: float, dmax: float) -> torch.Tensor:
    """Confidence of sensor depth [B,H,W]: 1 where finite and within [dmin, dmax], else 0."""
    ok = torch.isfinite(depth) & (depth >= dmin) & (depth <= dmax)
    return ok.to(depth.dtype if depth.is_floating_point() else torch.float32)


def is_rigid(T: torch.Tensor, tol: float = 1e-4) -> torch.Tensor:
    """[..., 4, 4] -> bool [...]: rotation orthonormal with det +1 and last row (0, 0, 0, 1)."""
    R = T[..., :3, :3]
    eye = torch.eye(3, dtype=T.dtype, device=T.device)
    orth = (R @ R.transpose(-1, -2) - eye).abs().amax(dim=(-1, -2)) < tol
    det = (torch.linalg.det(R) - 1).abs() < tol
    last = (T[..., 3, :] - torch.tensor([0, 0, 0, 1], dtype=T.dtype, device=T.device)).abs().amax(-1) < tol
    return orth & det & last
