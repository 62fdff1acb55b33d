"""Monodepth2-layout checkpoints: a folder with ``encoder.pth`` (state dict plus ``height``,
``width``, ``use_stereo``) and ``depth.pth``; edam adds ``edam.json`` with what the layout lacks
(loss, encoder width, epoch, step) and, for resuming, ``pose_encoder.pth``, ``pose.pth`` and
``adam.pth``."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import torch

from .networks import DepthDecoder, ResnetEncoder


@dataclass
class DepthCheckpoint:
    encoder: ResnetEncoder
    decoder: DepthDecoder
    height: int
    width: int
    use_stereo: bool
    info: dict


def save_depth(folder: str, encoder, decoder, height: int, width: int, use_stereo: bool, info: dict):
    os.makedirs(folder, exist_ok=True)
    enc = dict(encoder.state_dict())
    enc["height"] = height
    enc["width"] = width
    enc["use_stereo"] = use_stereo
    tmp = os.path.join(folder, "tmp.partial")
    torch.save(enc, tmp)
    os.replace(tmp, os.path.join(folder, "encoder.pth"))
    torch.save(decoder.state_dict(), tmp)
    os.replace(tmp, os.path.join(folder, "depth.pth"))
    with open(tmp, "w") as f:
        json.dump(info, f, indent=2)
    os.replace(tmp, os.path.join(folder, "edam.json"))


def load_depth(folder: str, map_location: str = "cpu") -> DepthCheckpoint:
    enc_path = os.path.join(folder, "encoder.pth")
    dec_path = os.path.join(folder, "depth.pth")
    for p in (enc_path, dec_path):
        if not os.path.isfile(p):
            raise FileNotFoundError(f"{p}: missing; a Monodepth2 checkpoint folder holds encoder.pth and depth.pth")
    enc_state = torch.load(enc_path, map_location=map_location, weights_only=False)
    for key in ("height", "width"):
        if key not in enc_state:
            raise ValueError(f"{enc_path}: no '{key}' key; expected a Monodepth2 encoder.pth")
    info = {}
    info_path = os.path.join(folder, "edam.json")
    if os.path.isfile(info_path):
        with open(info_path) as f:
            info = json.load(f)
    encoder = ResnetEncoder(1, width=float(info.get("encoder_width", 1.0)))
    own = encoder.state_dict()
    missing = [k for k in own if k not in enc_state]
    if missing:
        raise ValueError(f"{enc_path}: missing encoder weights, e.g. {missing[:3]}")
    encoder.load_state_dict({k: v for k, v in enc_state.items() if k in own})
    decoder = DepthDecoder(encoder.num_ch_enc)
    decoder.load_state_dict(torch.load(dec_path, map_location=map_location, weights_only=False))
    return DepthCheckpoint(
        encoder, decoder, int(enc_state["height"]), int(enc_state["width"]),
        bool(enc_state.get("use_stereo", False)), info,
    )
