"""Self-supervised Endo-Depth training (the Monodepth2 recipe) for edam.

    python -m edam_training.train --data ../shared/data/hamlyn/rectified01 --out runs/stereo \\
        --loss stereo --train-frames 0:500 --val-frames 500:600 --steps 4000

Resumable: rerunning the same command continues from ``OUT/latest``. Checkpoints are written in
the Monodepth2 layout (``encoder.pth`` with height/width/use_stereo, ``depth.pth``), so
``edam_training.export`` and the original code load them. Uses CUDA when present, else
``--threads`` CPU threads.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

from . import losses
from .checkpoint import save_depth
from .data import StereoDataset, open_sequence
from .networks import DepthDecoder, PoseDecoder, ResnetEncoder, disp_to_depth

MIN_DEPTH, MAX_DEPTH = 0.1, 100.0
BASELINE_UNITS = 0.1


def parse_range(text: str) -> range:
    a, b = text.split(":")
    return range(int(a), int(b))


class Model(torch.nn.Module):
    def __init__(self, loss: str, encoder_width: float):
        super().__init__()
        self.encoder = ResnetEncoder(1, encoder_width)
        self.decoder = DepthDecoder(self.encoder.num_ch_enc)
        self.use_pose = "mono" in loss
        if self.use_pose:
            self.pose_encoder = ResnetEncoder(2, encoder_width)
            self.pose_decoder = PoseDecoder(self.pose_encoder.num_ch_enc)


def compute_loss(model: Model, batch: dict, loss_kind: str, automask: bool = True,
                 smoothness_weight: float = losses.SMOOTHNESS_WEIGHT):
    target = batch["target"]
    net_in = batch.get("target_aug", target)
    outputs = model.decoder(model.encoder(net_in))
    n, _, h, w = target.shape
    K = batch["K"]
    mask = batch["mask"]
    sources, poses = [], []
    if "stereo" in loss_kind:
        sources.append(("s", batch["stereo"]))
    if model.use_pose:
        for key, sign in (("prev", -1), ("next", 1)):
            a = batch.get(key + "_aug", batch[key])
            pair = torch.cat([a, net_in] if sign < 0 else [net_in, a], 1)
            aa, tr = model.pose_decoder(model.pose_encoder(pair))
            poses.append((key, losses.pose_matrix(aa, tr, invert=sign < 0)))
            sources.append((key, batch[key]))
    total = 0.0
    for scale, disp in outputs.items():
        disp_full = F.interpolate(disp, size=(h, w), mode="bilinear", align_corners=False)
        _, depth = disp_to_depth(disp_full, MIN_DEPTH, MAX_DEPTH)
        warped = []
        for key, src in sources:
            if key == "s":
                warped.append(losses.stereo_warp(src, depth, K, BASELINE_UNITS))
            else:
                T = dict(poses)[key]
                warped.append(losses.temporal_warp(src, depth, K, T))
        rep = losses.reprojection_loss(target, warped, [s for _, s in sources], mask, automask)
        img_s = F.interpolate(target, size=disp.shape[-2:], mode="bilinear", align_corners=False)
        smooth = losses.smoothness(disp, img_s)
        total = total + rep + smoothness_weight / (2**scale) * smooth
    return total / len(outputs)


def load_gt_depth_mm(root: str, index: int) -> np.ndarray | None:
    from PIL import Image

    p = os.path.join(root, "depth01", f"{index:010d}.png")
    if not os.path.isfile(p):
        return None
    return np.asarray(Image.open(p), dtype=np.float32)


@torch.no_grad()
def validate(model: Model, val: StereoDataset, data_root: str, metres_per_unit: float, device) -> dict:
    """Mean abs_rel and RMSE (mm) with and without per-image median scaling, GT in (1, 300) mm."""
    model.eval()
    rows = {"none": [], "median": []}
    for i in val.indices:
        gt = load_gt_depth_mm(data_root, i)
        if gt is None:
            continue
        x = val._img("l", i)[None].to(device)
        disp = model.decoder(model.encoder(x))[0]
        disp = F.interpolate(disp, size=gt.shape, mode="bilinear", align_corners=False)
        _, depth = disp_to_depth(disp, MIN_DEPTH, MAX_DEPTH)
        pred = depth[0, 0].cpu().numpy() * metres_per_unit * 1000.0
        m = (gt > 1) & (gt < 300)
        if m.sum() == 0:
            continue
        g, p = gt[m], pred[m]
        for scaling in rows:
            q = p * (np.median(g) / np.median(p)) if scaling == "median" else p
            q = np.clip(q, 1, 300)
            rows[scaling].append((np.mean(np.abs(g - q) / g), math.sqrt(np.mean((g - q) ** 2))))
    model.train()
    out = {}
    for scaling, r in rows.items():
        if r:
            a = np.array(r)
            out[f"abs_rel_{scaling}"] = float(a[:, 0].mean())
            out[f"rmse_mm_{scaling}"] = float(a[:, 1].mean())
    return out


class WeightAverage:
    """An exponential moving average of the depth network's weights (Polyak averaging), the
    copy that is validated and saved for export when ``--ema`` is on.

    Why: with a constant learning rate the metric scale, which the network learns from the
    stereo baseline per image, moved 10-40 % from one 50-step checkpoint to the next (split A:
    unscaled abs_rel 0.107, 0.149, 0.148, 0.130 at steps 200-350, once 0.42), so the checkpoint
    chosen was partly luck. The average of the last ~1/(1-decay) steps' weights moves less.
    The decay ramps up as (1 + t) / (4 + t) (0.988 at step 250) so the random initial weights
    fade out quickly while a 250-step run still averages over its last ~80 steps.
    BatchNorm's running statistics are copied, not averaged: they already are averages."""

    def __init__(self, model: torch.nn.Module, decay: float):
        self.decay = decay
        self.model = copy.deepcopy(model)
        self.model.eval()
        for p in self.model.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: torch.nn.Module, step: int) -> None:
        d = min(self.decay, (1.0 + step) / (4.0 + step))
        for a, p in zip(self.model.parameters(), model.parameters()):
            a.mul_(d).add_(p.detach(), alpha=1.0 - d)
        for a, b in zip(self.model.buffers(), model.buffers()):
            a.copy_(b)


def save(out: str, name: str, model: Model, opt, args, state: dict, ema: WeightAverage | None = None) -> None:
    """Writes a checkpoint folder: the depth weights to export (the average with ``--ema``) in
    the Monodepth2 layout, and what resuming needs (the raw training weights as
    ``train_encoder.pth`` / ``train_depth.pth`` when they differ, ``adam.pth``)."""
    folder = os.path.join(out, name)
    info = {
        "loss": args.loss, "encoder_width": args.encoder_width, "step": state["step"],
        "epoch": state["epoch"], "metres_per_unit": state["metres_per_unit"],
        "train_frames": args.train_frames, "val_frames": args.val_frames,
        "data": os.path.abspath(args.data), "history": state["history"],
        "train_seconds": state["train_seconds"], "batch": args.batch, "lr": args.lr,
        "height": args.height, "width": args.width, "crop_zoom": args.crop_zoom,
        "colour": args.colour, "smoothness": args.smoothness, "extra_data": args.extra_data,
        "ema": args.ema, "lr_drop_at": args.lr_drop_at,
    }
    exported = ema.model if ema else model
    save_depth(folder, exported.encoder, exported.decoder, args.height, args.width,
               "stereo" in args.loss, info)
    if ema:
        torch.save(model.encoder.state_dict(), os.path.join(folder, "train_encoder.pth"))
        torch.save(model.decoder.state_dict(), os.path.join(folder, "train_depth.pth"))
    torch.save(opt.state_dict(), os.path.join(folder, "adam.pth"))
    if model.use_pose:
        torch.save(model.pose_encoder.state_dict(), os.path.join(folder, "pose_encoder.pth"))
        torch.save(model.pose_decoder.state_dict(), os.path.join(folder, "pose.pth"))


def load_latest(out: str, model: Model, opt, ema: WeightAverage | None = None) -> dict | None:
    folder = os.path.join(out, "latest")
    info_path = os.path.join(folder, "edam.json")
    if not os.path.isfile(info_path):
        return None
    info = json.load(open(info_path))
    enc = torch.load(os.path.join(folder, "encoder.pth"), weights_only=False)
    enc = {k: v for k, v in enc.items() if k not in ("height", "width", "use_stereo")}
    dec = torch.load(os.path.join(folder, "depth.pth"), weights_only=False)
    raw_enc, raw_dec = os.path.join(folder, "train_encoder.pth"), os.path.join(folder, "train_depth.pth")
    if ema:
        # The folder's export weights are the average; without raw weights (a checkpoint from
        # a run without --ema) the average starts from them.
        ema.model.encoder.load_state_dict(enc)
        ema.model.decoder.load_state_dict(dec)
    if os.path.isfile(raw_enc) and os.path.isfile(raw_dec):
        enc = torch.load(raw_enc, weights_only=False)
        dec = torch.load(raw_dec, weights_only=False)
    model.encoder.load_state_dict(enc)
    model.decoder.load_state_dict(dec)
    opt.load_state_dict(torch.load(os.path.join(folder, "adam.pth"), weights_only=False))
    if model.use_pose:
        model.pose_encoder.load_state_dict(torch.load(os.path.join(folder, "pose_encoder.pth"), weights_only=False))
        model.pose_decoder.load_state_dict(torch.load(os.path.join(folder, "pose.pth"), weights_only=False))
    return info


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="Hamlyn rectified folder or an edam synth stereo sequence")
    ap.add_argument("--out", required=True, help="run folder (resumes from OUT/latest)")
    ap.add_argument("--loss", choices=["stereo", "mono", "mono+stereo"], default="stereo")
    ap.add_argument("--train-frames", default="0:500")
    ap.add_argument("--val-frames", default="500:600")
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--steps", type=int, default=4000, help="total optimiser steps")
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--lr-drop-at", type=float, default=0.75, help="fraction of steps at which lr drops 10x")
    ap.add_argument("--encoder-width", type=float, default=1.0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--baseline-mm", type=float, help="stereo baseline (default: from the dataset)")
    ap.add_argument("--save-every", type=int, default=100)
    ap.add_argument("--val-every", type=int, default=250)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-minutes", type=float, help="stop (after saving) when this much time has passed")
    ap.add_argument("--no-automask", action="store_true")
    ap.add_argument("--smoothness", type=float, default=losses.SMOOTHNESS_WEIGHT,
                    help="edge-aware smoothness weight (Monodepth2: 1e-3)")
    ap.add_argument("--crop-zoom", type=float, default=1.0,
                    help="random resized crops zoomed up to this factor, K changed to match (1 = off)")
    ap.add_argument("--colour", choices=["basic", "strong"], default="basic",
                    help="colour augmentation: brightness/contrast/saturation, or also gamma and tint")
    ap.add_argument("--extra-data", action="append", default=[],
                    help="another stereo sequence (e.g. edam synth --stereo-baseline-mm) mixed into training, all its frames")
    ap.add_argument("--ema", type=float, default=0.0,
                    help="validate and save an exponential moving average of the weights with this decay (0 = off; e.g. 0.99)")
    args = ap.parse_args(argv)
    if not (0.0 <= args.ema < 1.0):
        ap.error(f"--ema {args.ema}: expected a decay in [0, 1)")

    torch.manual_seed(args.seed)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.type == "cpu":
        torch.set_num_threads(args.threads)
    seq = open_sequence(args.data, args.baseline_mm)
    metres_per_unit = seq.baseline_m / BASELINE_UNITS
    neighbours = "mono" in args.loss
    train = StereoDataset(seq, parse_range(args.train_frames), args.height, args.width, True, neighbours,
                          crop_zoom=args.crop_zoom, colour=args.colour)
    if args.extra_data:
        parts = [train]
        for extra in args.extra_data:
            eseq = open_sequence(extra)
            parts.append(StereoDataset(eseq, range(len(eseq.left)), args.height, args.width, True, neighbours,
                                       crop_zoom=args.crop_zoom, colour=args.colour))
        # The network's output is in units of 0.1 baselines, so sequences with another baseline
        # still teach it the same thing: disparity in baseline units.
        train = torch.utils.data.ConcatDataset(parts)
    val = StereoDataset(seq, parse_range(args.val_frames), args.height, args.width, False, False)
    model = Model(args.loss, args.encoder_width).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    state = {"step": 0, "epoch": 0, "history": [], "train_seconds": 0.0, "metres_per_unit": metres_per_unit}
    ema = WeightAverage(model, args.ema) if args.ema > 0 else None
    info = load_latest(args.out, model, opt, ema)
    if info:
        state.update({k: info[k] for k in ("step", "epoch", "history", "train_seconds")})
        print(f"resuming {args.out} at step {state['step']}", file=sys.stderr)
    loader = torch.utils.data.DataLoader(train, batch_size=args.batch, shuffle=True, drop_last=True,
                                         num_workers=0, generator=torch.Generator().manual_seed(args.seed + state["epoch"]))
    try:
        from tqdm import tqdm
        bar = tqdm(total=args.steps, initial=state["step"], desc=f"train {args.loss}", file=sys.stderr)
    except ImportError:  # pragma: no cover
        bar = None
    best = min((h.get("abs_rel_median", 1e9) for h in state["history"]), default=1e9)
    start = time.time()
    session_start = time.time()
    model.train()
    done = state["step"] >= args.steps
    while not done:
        for batch in loader:
            batch = {k: v.to(device) for k, v in batch.items()}
            lr = args.lr * (0.1 if state["step"] >= args.lr_drop_at * args.steps else 1.0)
            for g in opt.param_groups:
                g["lr"] = lr
            loss = compute_loss(model, batch, args.loss, not args.no_automask, args.smoothness)
            opt.zero_grad()
            loss.backward()
            opt.step()
            state["step"] += 1
            if ema:
                ema.update(model, state["step"])
            if bar:
                bar.update(1)
                bar.set_postfix(loss=f"{loss.item():.4f}")
            now = time.time()
            state["train_seconds"] += now - start
            start = now
            step = state["step"]
            last = step >= args.steps or (args.max_minutes and (now - session_start) > 60 * args.max_minutes)
            if step % args.val_every == 0 or last:
                metrics = validate(ema.model if ema else model, val, args.data, metres_per_unit, device)
                metrics.update({"step": step, "loss": float(loss.item()), "train_seconds": state["train_seconds"]})
                state["history"].append(metrics)
                print(json.dumps(metrics), file=sys.stderr)
                if metrics.get("abs_rel_median", 1e9) < best:
                    best = metrics["abs_rel_median"]
                    save(args.out, "best", model, opt, args, state, ema)
                start = time.time()
            if step % args.save_every == 0 or last:
                save(args.out, "latest", model, opt, args, state, ema)
                start = time.time()
            if last:
                done = True
                break
        state["epoch"] += 1
    if bar:
        bar.close()
    print(json.dumps({"step": state["step"], "train_seconds": state["train_seconds"], "best_abs_rel_median": best}))


if __name__ == "__main__":
    main()
