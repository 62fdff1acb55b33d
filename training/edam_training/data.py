"""Stereo (and temporal) training samples from the Hamlyn rectified layout or an ``edam synth``
stereo sequence (TUM layout with ``right.txt``).

Frames are resized to the training size with bilinear interpolation (``align_corners=False``),
exactly as edam resizes network inputs, and the intrinsics are scaled to match. A validity mask
excludes the black border of rectified frames (dark pixels connected to the image edge).
"""

from __future__ import annotations

import glob
import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image


@dataclass
class StereoSequence:
    left: list[str]
    right: list[str]
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    baseline_m: float


def _sorted_frames(folder: str) -> list[str]:
    files = glob.glob(os.path.join(folder, "*.jpg")) + glob.glob(os.path.join(folder, "*.png"))
    return sorted(files, key=lambda p: int(os.path.splitext(os.path.basename(p))[0]))


def _read_k(path: str) -> tuple[float, float, float, float]:
    k = np.loadtxt(path).reshape(3, 3)
    return float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])


def open_sequence(root: str, baseline_mm: float | None = None) -> StereoSequence:
    """Hamlyn (``image01/``, ``image02/``) or TUM with ``right.txt`` (``edam synth``)."""
    kpath = os.path.join(root, "intrinsics.txt")
    if not os.path.isfile(kpath):
        raise FileNotFoundError(f"{kpath}: missing; expected the 3x3 camera matrix")
    fx, fy, cx, cy = _read_k(kpath)
    if os.path.isdir(os.path.join(root, "image01")):
        left = _sorted_frames(os.path.join(root, "image01"))
        right = [os.path.join(root, "image02", os.path.basename(p)) for p in left]
        if baseline_mm is None:
            baseline_mm = _baseline_from_readme(root)
    elif os.path.isfile(os.path.join(root, "right.txt")):
        left = _tum_list(root, "rgb.txt")
        right = _tum_list(root, "right.txt")
        if baseline_mm is None:
            baseline_mm = _baseline_from_scene(root)
    else:
        raise ValueError(f"{root}: expected image01/ + image02/ (Hamlyn) or rgb.txt + right.txt (edam synth)")
    missing = [p for p in right if not os.path.isfile(p)]
    if missing:
        raise FileNotFoundError(f"{missing[0]}: right view missing ({len(missing)} in all)")
    if len(left) != len(right) or not left:
        raise ValueError(f"{root}: {len(left)} left and {len(right)} right frames")
    if baseline_mm is None or not baseline_mm > 0:
        raise ValueError(f"{root}: stereo baseline unknown; pass --baseline-mm")
    w, h = Image.open(left[0]).size
    return StereoSequence(left, right, fx, fy, cx, cy, w, h, baseline_mm / 1000.0)


def _tum_list(root: str, name: str) -> list[str]:
    out = []
    with open(os.path.join(root, name)) as f:
        for line in f:
            line = line.strip()
            if line and not line.startswith("#"):
                out.append(os.path.join(root, line.split()[1]))
    return out


def _baseline_from_readme(root: str) -> float | None:
    """Hamlyn rectified01's README states its baseline ("Stereo baseline: 5.382236 mm")."""
    path = os.path.join(root, "README.md")
    if os.path.isfile(path):
        import re

        m = re.search(r"Stereo baseline:\s*([0-9.]+)\s*mm", open(path).read())
        if m:
            return float(m.group(1))
    return None


def _baseline_from_scene(root: str) -> float | None:
    import json

    path = os.path.join(root, "scene.json")
    if not os.path.isfile(path):
        return None
    scene = json.load(open(path))

    def find(d):
        if isinstance(d, dict):
            for k, v in d.items():
                if "baseline" in k and isinstance(v, (int, float)) and v > 0:
                    return v * 1000.0 if k.endswith("_m") else float(v)
                r = find(v)
                if r:
                    return r
        return None

    return find(scene)


def load_rgb(path: str, height: int, width: int) -> torch.Tensor:
    """3 x H x W float in [0, 1], resized as edam does."""
    img = np.asarray(Image.open(path).convert("RGB"), dtype=np.float32) / 255.0
    t = torch.from_numpy(img).permute(2, 0, 1)[None]
    if t.shape[-2:] != (height, width):
        t = F.interpolate(t, size=(height, width), mode="bilinear", align_corners=False)
    return t[0]


def border_mask(rgb: torch.Tensor, max_level: float = 12 / 255, dilate: int = 2) -> torch.Tensor:
    """1 x H x W, 1 = valid: removes dark columns/rows reaching the image edge (the black border).

    A cheap stand-in for the flood fill edam uses at run time: a pixel is border if it is dark
    and its whole row-run to the left or right edge (or column-run to the top or bottom) is
    dark, which covers the rectification bands.
    """
    dark = rgb.max(0).values <= max_level
    h, w = dark.shape
    left = torch.cumprod(dark.int(), 1).bool()
    right = torch.cumprod(dark.int().flip(1), 1).flip(1).bool()
    top = torch.cumprod(dark.int(), 0).bool()
    bottom = torch.cumprod(dark.int().flip(0), 0).flip(0).bool()
    border = (left | right | top | bottom).float()[None, None]
    if dilate:
        border = F.max_pool2d(border, 2 * dilate + 1, 1, dilate)
    return 1.0 - border[0]


class StereoDataset(torch.utils.data.Dataset):
    """Samples of (left, right, temporal neighbours) with the scaled K and a border mask.

    ``flip`` augments by mirroring both views and swapping them, which keeps a valid rectified
    pair (the mirrored right view is a left view); ``neighbours`` adds frames t-1 and t+1 of the
    left view for the monocular loss.
    """

    def __init__(self, seq: StereoSequence, indices, height: int, width: int,
                 augment: bool = True, neighbours: bool = False, cache: bool = True,
                 crop_zoom: float = 1.0, colour: str = "basic"):
        self.seq, self.h, self.w = seq, height, width
        if not crop_zoom >= 1.0:
            raise ValueError(f"crop_zoom = {crop_zoom}: expected at least 1 (1 = no crops)")
        if colour not in ("basic", "strong"):
            raise ValueError(f"colour = {colour!r}: expected 'basic' or 'strong'")
        # Random resized crops (zoom up to crop_zoom) need the full-resolution frames; they are
        # cached as uint8 (600 stereo pairs at 640x480: 1.1 GB) and cropped per sample.
        self.crop_zoom, self.colour = crop_zoom, colour
        self.full_cache: dict[tuple[str, int], torch.Tensor] = {}
        lo, hi = min(indices), max(indices)
        # Temporal neighbours must exist inside the range.
        self.indices = [i for i in indices if not neighbours or (lo < i < hi)]
        self.augment, self.neighbours = augment, neighbours
        self.cache: dict[tuple[str, int], torch.Tensor] = {} if cache else None
        sx, sy = width / seq.width, height / seq.height
        self.K = torch.tensor([
            [seq.fx * sx, 0, (seq.cx + 0.5) * sx - 0.5],
            [0, seq.fy * sy, (seq.cy + 0.5) * sy - 0.5],
            [0, 0, 1],
        ], dtype=torch.float32)

    def __len__(self) -> int:
        return len(self.indices)

    def _img(self, side: str, i: int) -> torch.Tensor:
        key = (side, i)
        if self.cache is not None and key in self.cache:
            return self.cache[key]
        path = (self.seq.left if side == "l" else self.seq.right)[i]
        t = load_rgb(path, self.h, self.w)
        if self.cache is not None:
            self.cache[key] = t
        return t

    def _full(self, side: str, i: int) -> torch.Tensor:
        key = (side, i)
        t = self.full_cache.get(key)
        if t is None:
            path = (self.seq.left if side == "l" else self.seq.right)[i]
            t = torch.from_numpy(np.asarray(Image.open(path).convert("RGB"), dtype=np.uint8).copy())
            t = t.permute(2, 0, 1).contiguous()
            self.full_cache[key] = t
        return t

    def _crop(self, side: str, i: int, box: tuple[int, int, int, int]) -> torch.Tensor:
        x0, y0, cw, ch = box
        t = self._full(side, i)[:, y0:y0 + ch, x0:x0 + cw].float()[None] / 255.0
        return F.interpolate(t, size=(self.h, self.w), mode="bilinear", align_corners=False)[0]

    def _crop_box(self) -> tuple[int, int, int, int] | None:
        """A random window of the full frame, zoomed by up to ``crop_zoom``, with the frame's
        aspect ratio (the same window for every view of the sample keeps the pair rectified)."""
        if not (self.augment and self.crop_zoom > 1.0):
            return None
        zoom = float(torch.empty(()).uniform_(1.0, self.crop_zoom))
        W, H = self.seq.width, self.seq.height
        cw, ch = max(8, round(W / zoom)), max(8, round(H / zoom))
        x0 = int(torch.randint(0, W - cw + 1, ()))
        y0 = int(torch.randint(0, H - ch + 1, ()))
        return x0, y0, cw, ch

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        i = self.indices[k]
        box = self._crop_box()
        if box is None:
            get = self._img
            sample = {"K": self.K.clone()}
        else:
            x0, y0, cw, ch = box
            get = lambda side, j: self._crop(side, j, box)  # noqa: E731
            sx, sy = self.w / cw, self.h / ch
            # The crop's camera: pixel centres at integers, as for the whole-frame K above.
            sample = {"K": torch.tensor([
                [self.seq.fx * sx, 0, (self.seq.cx - x0 + 0.5) * sx - 0.5],
                [0, self.seq.fy * sy, (self.seq.cy - y0 + 0.5) * sy - 0.5],
                [0, 0, 1],
            ], dtype=torch.float32)}
        left, right = get("l", i), get("r", i)
        flip = self.augment and torch.rand(()) < 0.5
        if flip:
            # Mirror and swap: flip(right) is a left view of the mirrored scene. The principal
            # point mirrors too.
            left, right = right.flip(-1), left.flip(-1)
            sample["K"][0, 2] = self.w - 1 - sample["K"][0, 2]
        sample["target"], sample["stereo"] = left, right
        if self.neighbours:
            prev, nxt = get("l", i - 1), get("l", i + 1)
            if flip:
                # The temporal neighbours must be of the same (mirrored right) camera.
                prev, nxt = get("r", i - 1).flip(-1), get("r", i + 1).flip(-1)
            sample["prev"], sample["next"] = prev, nxt
        if self.augment:
            # Colour jitter applied identically to all views (brightness, contrast, saturation).
            b = 1 + (torch.rand(()) - 0.5) * 0.4
            c = 1 + (torch.rand(()) - 0.5) * 0.4
            s = 1 + (torch.rand(()) - 0.5) * 0.4
            # "strong": also a gamma in [0.7, 1.4] and per-channel gains of +-10 % (the tint
            # and exposure of another scope or light source), still the same for every view.
            g = float(torch.empty(()).uniform_(0.7, 1.4)) if self.colour == "strong" else 1.0
            gains = (1 + (torch.rand(3, 1, 1) - 0.5) * 0.2) if self.colour == "strong" else None
            for key in ("target", "stereo", "prev", "next"):
                if key in sample:
                    x = sample[key]
                    if gains is not None:
                        x = (x.clamp(0, 1) ** g * gains).clamp(0, 1)
                    sample[key + "_aug"] = _jitter(x, b, c, s)
        sample["mask"] = border_mask(sample["target"]) * border_mask(sample["stereo"])
        return sample


def _jitter(x: torch.Tensor, b, c, s) -> torch.Tensor:
    x = x * b
    mean = x.mean()
    x = (x - mean) * c + mean
    grey = x.mean(0, keepdim=True)
    x = (x - grey) * s + grey
    return x.clamp(0, 1)
