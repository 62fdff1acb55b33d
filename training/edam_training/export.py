"""Export an Endo-Depth / Monodepth2 depth network to ONNX for edam.

    python -m edam_training.export --checkpoint DIR --out model.onnx [--fp16 F.onnx] \\
        [--int8 Q.onnx --calibration-dir FRAMES [--no-fold]] [--metres-per-unit 0.052864] [--loss stereo]

``DIR`` is a Monodepth2 checkpoint folder (``encoder.pth`` with ``height``/``width``/
``use_stereo``, ``depth.pth``): the published Endo-Depth weights convert with this one command.
``--random --height H --width W`` exports an untrained network (for benchmarks). The export is
checked: ONNX Runtime and PyTorch must agree to 1e-4 on the same input. The model carries its
input size, metric scale, disparity range and loss as metadata, which edam reads. The int8 model
is folded (``edam_training.qdq_fold``: padding and upsampling stay 8-bit, outputs bit-identical).
"""

from __future__ import annotations

import argparse
import glob
import os
import sys

import numpy as np
import onnx
import torch

from . import qdq_fold
from .checkpoint import load_depth
from .networks import DepthDecoder, DepthNet, ResnetEncoder

PARITY_TOLERANCE = 1e-4


def build(args) -> tuple[DepthNet, int, int, str]:
    if args.checkpoint:
        ck = load_depth(args.checkpoint)
        loss = args.loss or ck.info.get("loss") or ("stereo" if ck.use_stereo else "mono")
        return DepthNet(ck.encoder, ck.decoder), ck.height, ck.width, loss
    if not (args.height and args.width):
        sys.exit("--random needs --height and --width")
    torch.manual_seed(args.seed)
    enc = ResnetEncoder(1, width=args.encoder_width)
    return DepthNet(enc, DepthDecoder(enc.num_ch_enc)), args.height, args.width, args.loss or "untrained"


def add_metadata(path: str, meta: dict[str, str]) -> None:
    model = onnx.load(path)
    del model.metadata_props[:]
    for k, v in meta.items():
        p = model.metadata_props.add()
        p.key, p.value = k, str(v)
    onnx.save(model, path)


def load_frames(folder: str, count: int, height: int, width: int, first: int = 0, last: int | None = None) -> np.ndarray:
    """Calibration frames, resized as edam resizes (bilinear, align_corners=False), in [0, 1]."""
    from PIL import Image

    files = sorted(glob.glob(os.path.join(folder, "*.jpg")) + glob.glob(os.path.join(folder, "*.png")))
    if not files:
        sys.exit(f"{folder}: no .jpg or .png frames for calibration")
    files = files[first : last]
    if not files:
        sys.exit(f"{folder}: no calibration frames in the range {first}:{last}")
    step = max(1, len(files) // count)
    out = []
    for f in files[::step][:count]:
        img = np.asarray(Image.open(f).convert("RGB"), dtype=np.float32) / 255.0
        t = torch.from_numpy(img).permute(2, 0, 1)[None]
        t = torch.nn.functional.interpolate(t, size=(height, width), mode="bilinear", align_corners=False)
        out.append(t.numpy())
    return np.concatenate(out, 0)


def check_parity(net: DepthNet, path: str, x: np.ndarray, tolerance: float) -> float:
    import onnxruntime as ort

    with torch.no_grad():
        ref = net(torch.from_numpy(x)).numpy()
    sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    got = sess.run(None, {sess.get_inputs()[0].name: x})[0]
    diff = float(np.abs(ref - got).max())
    if diff > tolerance:
        sys.exit(f"{path}: ONNX Runtime differs from PyTorch by {diff:.2e} > {tolerance:.0e}")
    return diff


def quantize_int8(fp32: str, out: str, frames: np.ndarray) -> None:
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter(frames[i : i + 1] for i in range(len(frames)))

        def get_next(self):
            x = next(self.it, None)
            return None if x is None else {"image": x}

    pre = out + ".pre.onnx"
    quant_pre_process(fp32, pre, skip_symbolic_shape=True)
    quantize_static(
        pre, out, Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
    )
    os.remove(pre)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="Monodepth2 checkpoint folder (encoder.pth, depth.pth)")
    src.add_argument("--random", action="store_true", help="export an untrained network")
    ap.add_argument("--height", type=int)
    ap.add_argument("--width", type=int)
    ap.add_argument("--encoder-width", type=float, default=1.0, help="channel multiplier (random only)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True, help="fp32 ONNX output")
    ap.add_argument("--fp16", help="also write an fp16 model here")
    ap.add_argument("--int8", help="also write a static int8 (QDQ) model here")
    ap.add_argument("--no-fold", action="store_true",
                    help="keep the int8 graph as quantize_static writes it (see edam_training.qdq_fold)")
    ap.add_argument("--calibration-dir", help="frames for int8 calibration (e.g. Hamlyn image01/)")
    ap.add_argument("--calibration-count", type=int, default=64)
    ap.add_argument("--calibration-range", default="0:", help="FIRST:LAST frame indices (keep validation frames out)")
    ap.add_argument("--metres-per-unit", type=float, default=0.052864,
                    help="metric scale; stereo models: baseline_m / 0.1 (Hamlyn: 0.052864)")
    ap.add_argument("--min-depth", type=float, default=0.1)
    ap.add_argument("--max-depth", type=float, default=100.0)
    ap.add_argument("--loss", help="stereo | mono | mono+stereo (default: from the checkpoint)")
    ap.add_argument("--opset", type=int, default=17)
    args = ap.parse_args(argv)

    net, height, width, loss = build(args)
    if height % 32 or width % 32:
        sys.exit(f"input {width}x{height}: ResNet18 needs sizes divisible by 32")
    net.eval()
    dummy = torch.rand(1, 3, height, width)
    torch.onnx.export(
        net, (dummy,), args.out, input_names=["image"], output_names=["disp"],
        opset_version=args.opset, dynamo=False,
    )
    meta = {
        "height": height, "width": width, "metres_per_unit": args.metres_per_unit,
        "min_depth": args.min_depth, "max_depth": args.max_depth, "loss": loss,
        "producer": "edam_training.export",
    }
    add_metadata(args.out, meta)
    x = np.random.default_rng(1).random((1, 3, height, width), dtype=np.float32)
    diff = check_parity(net, args.out, x, PARITY_TOLERANCE)
    print(f"{args.out}: {width}x{height}, loss {loss}; ONNX Runtime vs PyTorch max |diff| {diff:.2e}")
    if args.fp16:
        from onnxruntime.transformers.float16 import convert_float_to_float16

        m = convert_float_to_float16(onnx.load(args.out), keep_io_types=True)
        onnx.save(m, args.fp16)
        add_metadata(args.fp16, meta | {"precision": "fp16"})
        print(f"{args.fp16}: fp16 (float32 input and output)")
    if args.int8:
        lo, _, hi = args.calibration_range.partition(":")
        frames = (load_frames(args.calibration_dir, args.calibration_count, height, width, int(lo or 0), int(hi) if hi else None)
                  if args.calibration_dir else np.random.default_rng(2).random((8, 3, height, width), dtype=np.float32))
        quantize_int8(args.out, args.int8, frames)
        folded = "no" if args.no_fold else ",".join(f"{k}={v}" for k, v in qdq_fold.fold_file(args.int8, args.int8).items())
        add_metadata(args.int8, meta | {"precision": "int8-qdq", "qdq_fold": folded,
                                        "calibration": args.calibration_dir or "random"})
        print(f"{args.int8}: static int8 QDQ, calibrated on {len(frames)} frames; folded: {folded}")


if __name__ == "__main__":
    main()
