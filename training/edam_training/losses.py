"""The Monodepth2 losses: SSIM + L1 photometric error, per-pixel minimum reprojection,
auto-masking, edge-aware smoothness, and the stereo and temporal warps."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

ALPHA = 0.85
SMOOTHNESS_WEIGHT = 1e-3


class SSIM(nn.Module):
    """Per-pixel SSIM over 3x3 windows with reflection padding
    (C1 = 0.01^2, C2 = 0.03^2, intensities in [0, 1])."""

    def __init__(self):
        super().__init__()
        self.pool = nn.AvgPool2d(3, 1)
        self.pad = nn.ReflectionPad2d(1)

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        x, y = self.pad(x), self.pad(y)
        mx, my = self.pool(x), self.pool(y)
        sx = self.pool(x * x) - mx * mx
        sy = self.pool(y * y) - my * my
        sxy = self.pool(x * y) - mx * my
        c1, c2 = 0.01**2, 0.03**2
        num = (2 * mx * my + c1) * (2 * sxy + c2)
        den = (mx * mx + my * my + c1) * (sx + sy + c2)
        return num / den


_ssim = SSIM()


def photometric_error(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """alpha * (1 - SSIM) / 2 + (1 - alpha) * L1, averaged over channels: N x 1 x H x W."""
    l1 = (pred - target).abs().mean(1, keepdim=True)
    ssim = ((1 - _ssim(pred, target)) / 2).clamp(0, 1).mean(1, keepdim=True)
    return ALPHA * ssim + (1 - ALPHA) * l1


def smoothness(disp: torch.Tensor, img: torch.Tensor) -> torch.Tensor:
    """Edge-aware smoothness of the mean-normalised disparity."""
    d = disp / (disp.mean((2, 3), keepdim=True) + 1e-7)
    dx = (d[..., :, :-1] - d[..., :, 1:]).abs()
    dy = (d[..., :-1, :] - d[..., 1:, :]).abs()
    ix = (img[..., :, :-1] - img[..., :, 1:]).abs().mean(1, keepdim=True)
    iy = (img[..., :-1, :] - img[..., 1:, :]).abs().mean(1, keepdim=True)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()


def pixel_grid(n: int, h: int, w: int, device=None) -> torch.Tensor:
    ys, xs = torch.meshgrid(torch.arange(h, device=device, dtype=torch.float32),
                            torch.arange(w, device=device, dtype=torch.float32), indexing="ij")
    return torch.stack([xs, ys], 0)[None].expand(n, 2, h, w)


def sample(img: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear lookup at pixel coordinates uv (N x 2 x H x W, pixel centres at integers)."""
    h, w = img.shape[-2:]
    gx = (uv[:, 0] + 0.5) / w * 2 - 1
    gy = (uv[:, 1] + 0.5) / h * 2 - 1
    grid = torch.stack([gx, gy], -1)
    return F.grid_sample(img, grid, mode="bilinear", padding_mode="border", align_corners=False)


def stereo_warp(source_right: torch.Tensor, depth: torch.Tensor, K: torch.Tensor,
                baseline_units: float = 0.1) -> torch.Tensor:
    """The right view resampled into the left camera: a left pixel u sees the right image at
    u - fx * B / Z (rectified pair, right camera at +B along x)."""
    n, _, h, w = depth.shape
    fx = K[:, 0, 0].view(n, 1, 1)
    uv = pixel_grid(n, h, w, depth.device).clone()
    uv[:, 0] = uv[:, 0] - fx * baseline_units / depth[:, 0]
    return sample(source_right, uv)


def rot_from_axis_angle(aa: torch.Tensor) -> torch.Tensor:
    theta = aa.norm(dim=1, keepdim=True).clamp_min(1e-8)
    k = aa / theta
    kx, ky, kz = k[:, 0], k[:, 1], k[:, 2]
    z = torch.zeros_like(kx)
    K = torch.stack([z, -kz, ky, kz, z, -kx, -ky, kx, z], 1).view(-1, 3, 3)
    eye = torch.eye(3, device=aa.device)[None]
    s = torch.sin(theta).view(-1, 1, 1)
    c = torch.cos(theta).view(-1, 1, 1)
    return eye + s * K + (1 - c) * (K @ K)


def pose_matrix(axis_angle: torch.Tensor, translation: torch.Tensor, invert: bool) -> torch.Tensor:
    """4x4 source_from_target from the pose network's output (Monodepth2 convention)."""
    R = rot_from_axis_angle(axis_angle)
    t = translation.view(-1, 3, 1)
    if invert:
        R = R.transpose(1, 2)
        t = -R @ t
    T = torch.eye(4, device=R.device).repeat(R.shape[0], 1, 1)
    T[:, :3, :3] = R
    T[:, :3, 3:] = t
    return T


def temporal_warp(source: torch.Tensor, depth: torch.Tensor, K: torch.Tensor,
                  source_from_target: torch.Tensor) -> torch.Tensor:
    """The source frame resampled into the target camera through depth and a relative pose."""
    n, _, h, w = depth.shape
    uv = pixel_grid(n, h, w, depth.device).reshape(n, 2, -1)
    ones = torch.ones(n, 1, h * w, device=depth.device)
    rays = torch.linalg.inv(K) @ torch.cat([uv, ones], 1)
    pts = rays * depth.view(n, 1, -1)
    pts = source_from_target[:, :3, :3] @ pts + source_from_target[:, :3, 3:]
    proj = K @ pts
    z = proj[:, 2:].clamp_min(1e-6)
    uv_src = (proj[:, :2] / z).view(n, 2, h, w)
    return sample(source, uv_src)


def reprojection_loss(target: torch.Tensor, warped: list[torch.Tensor], sources: list[torch.Tensor],
                      mask: torch.Tensor, automask: bool = True) -> torch.Tensor:
    """Per-pixel minimum over sources of the photometric error, with auto-masking: pixels where
    an unwarped source already matches better than any warp (static camera, textureless or
    moving-with-camera regions) are dropped. ``mask`` (N x 1 x H x W) removes the black border.
    """
    errors = [photometric_error(w_, target) for w_ in warped]
    reproj = torch.cat(errors, 1)
    if automask:
        identity = torch.cat([photometric_error(s, target) for s in sources], 1)
        # Tiny noise breaks ties as Monodepth2 does.
        identity = identity + torch.randn_like(identity) * 1e-5
        combined = torch.cat([identity, reproj], 1)
        best, idx = combined.min(1, keepdim=True)
        keep = (idx >= identity.shape[1]).float() * mask
    else:
        best = reproj.min(1, keepdim=True).values
        keep = mask
    return (best * keep).sum() / keep.sum().clamp_min(1.0)
