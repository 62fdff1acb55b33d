"""Tests of the training package: losses against hand-computed values, the stereo warp, SSIM,
a short training run, checkpoint layout and export parity."""

import json
import math
import os
import sys

import numpy as np
import pytest
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from edam_training import losses  # noqa: E402
from edam_training.checkpoint import load_depth, save_depth  # noqa: E402
from edam_training.networks import DepthDecoder, DepthNet, ResnetEncoder, disp_to_depth  # noqa: E402

torch.set_num_threads(2)


def test_photometric_error_by_hand():
    # Identical images: SSIM = 1, L1 = 0 -> error 0.
    x = torch.rand(1, 3, 8, 8)
    assert losses.photometric_error(x, x).abs().max() < 1e-6
    # Constant images 0.2 vs 0.5: L1 = 0.3; SSIM of constants a, b (no variance) =
    # (2ab + C1) / (a^2 + b^2 + C1).
    a, b, c1 = 0.2, 0.5, 0.01**2
    ssim = (2 * a * b + c1) / (a * a + b * b + c1)
    expected = 0.85 * (1 - ssim) / 2 + 0.15 * 0.3
    got = losses.photometric_error(torch.full((1, 3, 6, 6), a), torch.full((1, 3, 6, 6), b))
    assert torch.allclose(got, torch.full_like(got, expected), atol=1e-6)


def test_ssim_reference_value():
    # A 3x3 window of x = [0..8]/8 against y = x^2: the centre pixel's SSIM computed by hand from
    # the window statistics (population variance, as the 3x3 average pool gives).
    x = torch.arange(9, dtype=torch.float64).view(1, 1, 3, 3) / 8
    y = x**2
    xs, ys = x.flatten(), y.flatten()
    mx, my = xs.mean(), ys.mean()
    vx, vy = ((xs - mx) ** 2).mean(), ((ys - my) ** 2).mean()
    cov = ((xs - mx) * (ys - my)).mean()
    c1, c2 = 0.01**2, 0.03**2
    ref = ((2 * mx * my + c1) * (2 * cov + c2)) / ((mx**2 + my**2 + c1) * (vx + vy + c2))
    got = losses.SSIM()(x, y)[0, 0, 1, 1]
    assert abs(float(got) - float(ref)) < 1e-9


def test_stereo_warp_maps_a_known_disparity_exactly():
    # Right image = left shifted by d pixels (u_r = u_l - d): warping the right view with the
    # depth that corresponds to d must give back the left image (away from the borders).
    n, h, w, d = 1, 6, 32, 3
    left = torch.rand(n, 3, h, w)
    right = torch.zeros_like(left)
    right[..., : w - d] = left[..., d:]
    fx = 40.0
    K = torch.tensor([[[fx, 0, w / 2], [0, fx, h / 2], [0, 0, 1]]])
    depth = torch.full((n, 1, h, w), fx * 0.1 / d)  # Z = fx * B / d, B = 0.1 units
    warped = losses.stereo_warp(right, depth, K, 0.1)
    assert torch.allclose(warped[..., d:], left[..., d:], atol=1e-5)


def test_smoothness_by_hand():
    # Disparity ramp 1, 2, 3 along x on a flat image: |dx d*| = 1 / mean(d) = 0.5, dy = 0.
    disp = torch.tensor([[[[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]]]])
    img = torch.zeros(1, 3, 2, 3)
    assert abs(float(losses.smoothness(disp, img)) - 0.5) < 1e-6


def test_automask_drops_pixels_where_no_warp_helps():
    target = torch.rand(1, 3, 8, 8)
    good = target.clone()
    mask = torch.ones(1, 1, 8, 8)
    # The unwarped source equals the target: every pixel is auto-masked, loss 0.
    assert float(losses.reprojection_loss(target, [torch.rand_like(target)], [good], mask)) == 0.0
    # Without auto-masking the bad warp is penalised.
    assert float(losses.reprojection_loss(target, [torch.rand_like(target)], [good], mask, automask=False)) > 0.05


def test_disp_to_depth_matches_edam():
    _, depth = disp_to_depth(torch.tensor([1.0, 0.0, 0.1]))
    assert torch.allclose(depth, torch.tensor([0.1, 100.0, 1 / 1.009]), atol=1e-5)


def synthetic_stereo_batch(n=4, h=64, w=96, d=4.0):
    """Random textures with a constant disparity of d pixels: an exact stereo pair."""
    g = torch.Generator().manual_seed(0)
    base = torch.rand(n, 3, h // 4, w // 4 + 8, generator=g)
    big = torch.nn.functional.interpolate(base, size=(h, w + 32), mode="bilinear", align_corners=False)
    left = big[..., 16 : 16 + w]
    right = big[..., 16 + int(d) : 16 + int(d) + w]  # u_r = u_l - d
    K = torch.tensor([[60.0, 0, w / 2], [0, 60.0, h / 2], [0, 0, 1]]).repeat(n, 1, 1)
    return {"target": left, "stereo": right, "K": K, "mask": torch.ones(n, 1, h, w)}


def smooth_stereo_batch(n=4, h=64, w=96, d=8, fx=30.0, texture_px=8):
    """A rectified pair of smooth random textures (features about ``texture_px`` wide) with a
    constant disparity of ``d`` pixels, so the true depth is ``fx * 0.1 / d`` network units."""
    g = torch.Generator().manual_seed(0)
    base = torch.rand(n, 3, h // texture_px, (w + 32) // texture_px, generator=g)
    big = torch.nn.functional.interpolate(base, size=(h, w + 32), mode="bicubic", align_corners=False).clamp(0, 1)
    left = big[..., 16 : 16 + w]
    right = big[..., 16 + d : 16 + d + w]  # u_r = u_l - d
    K = torch.tensor([[fx, 0, w / 2], [0, fx, h / 2], [0, 0, 1]]).repeat(n, 1, 1)
    return {"target": left, "stereo": right, "K": K, "mask": torch.ones(n, 1, h, w)}


def test_the_stereo_loss_pulls_the_disparity_to_the_truth():
    """What training must do, checked on the quantity itself instead of a loss margin that
    depends on the CPU's rounding: an untrained network predicts about 15 px of disparity
    here (sigmoid 0.5: depth 0.2 units, fx * 0.1 / 0.2 = 15 px); the pair's true disparity is
    8 px and the texture is smooth enough (8 px features) for the photometric error to see
    the difference. 30 Adam steps must close most of the gap (measured 15.08 -> 8.29 px and
    loss 0.335 -> 0.184 on one and on two threads; the bar is half the gap and 20 % of loss).
    One thread, so the run is the same whatever the machine's core count."""
    from edam_training.networks import disp_to_depth
    from edam_training.train import MAX_DEPTH, MIN_DEPTH, Model, compute_loss

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(0)
        model = Model("stereo", encoder_width=0.25)
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        fx, d = 30.0, 8
        batch = smooth_stereo_batch(d=d, fx=fx)

        def median_disparity_px():
            with torch.no_grad():
                disp = model.decoder(model.encoder(batch["target"]))[0]
                _, depth = disp_to_depth(disp, MIN_DEPTH, MAX_DEPTH)
                # Away from the borders, where the warp leaves the image.
                return float((fx * 0.1 / depth)[..., 8:-8, 16:-16].median())

        before = median_disparity_px()
        history = []
        for _ in range(30):
            loss = compute_loss(model, batch, "stereo")
            opt.zero_grad()
            loss.backward()
            opt.step()
            history.append(float(loss.detach()))
        after = median_disparity_px()
    finally:
        torch.set_num_threads(threads)
    assert abs(before - d) > 5, before  # the test only means something if it starts far off
    assert abs(after - d) < 0.5 * abs(before - d), (before, after)
    assert history[-1] < 0.8 * history[0], history


def test_mono_loss_runs_with_the_pose_network():
    from edam_training.train import Model, compute_loss

    model = Model("mono+stereo", encoder_width=0.25)
    batch = synthetic_stereo_batch(n=2)
    batch["prev"] = batch["target"].roll(1, -1)
    batch["next"] = batch["target"].roll(-1, -1)
    loss = compute_loss(model, batch, "mono+stereo")
    loss.backward()
    assert math.isfinite(float(loss))
    assert model.pose_decoder.pose2.weight.grad is not None


def test_checkpoint_layout_and_export_parity(tmp_path):
    from edam_training import export

    torch.manual_seed(0)
    enc = ResnetEncoder(1, width=0.25)
    dec = DepthDecoder(enc.num_ch_enc)
    save_depth(str(tmp_path / "ck"), enc, dec, 64, 96, True, {"loss": "stereo", "encoder_width": 0.25})
    state = torch.load(tmp_path / "ck" / "encoder.pth", weights_only=False)
    assert (state["height"], state["width"], state["use_stereo"]) == (64, 96, True)
    assert "encoder.conv1.weight" in state and "encoder.layer4.1.bn2.running_var" in state
    dec_keys = torch.load(tmp_path / "ck" / "depth.pth", weights_only=False).keys()
    assert "decoder.0.conv.conv.weight" in dec_keys and "decoder.13.conv.weight" in dec_keys
    ck = load_depth(str(tmp_path / "ck"))
    assert (ck.height, ck.width) == (64, 96)
    out = tmp_path / "m.onnx"
    export.main(["--checkpoint", str(tmp_path / "ck"), "--out", str(out)])
    import onnx

    meta = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert meta["height"] == "64" and meta["loss"] == "stereo"
    # export.main already enforced parity at 1e-4; check it again independently.
    import onnxruntime as ort

    net = DepthNet(ck.encoder, ck.decoder).eval()
    x = np.random.default_rng(3).random((1, 3, 64, 96), dtype=np.float32)
    with torch.no_grad():
        ref = net(torch.from_numpy(x)).numpy()
    got = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"]).run(None, {"image": x})[0]
    assert np.abs(ref - got).max() <= 1e-4


def test_missing_checkpoint_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="encoder.pth"):
        load_depth(str(tmp_path))


def test_int8_fold_keeps_outputs_and_moves_padding_and_upsampling_to_8_bit(tmp_path):
    """The int8 export folds Q/DQ around the decoder's reflection pads and nearest upsampling;
    the folded graph must give bit-identical outputs on real-looking input, and no float Pad or
    Resize may remain."""
    import onnx

    from edam_training import export, qdq_fold

    plain, folded = tmp_path / "plain.onnx", tmp_path / "folded.onnx"
    common = ["--random", "--height", "64", "--width", "96", "--encoder-width", "0.25", "--out", str(tmp_path / "f.onnx")]
    export.main(common + ["--int8", str(plain), "--no-fold"])
    export.main(common + ["--int8", str(folded)])

    def ops(path):
        g = onnx.load(str(path)).graph
        return [n.op_type for n in g.node]

    p, f = ops(plain), ops(folded)
    assert "Resize" in p and "Pad" in p
    assert "Resize" not in f and f.count("Expand") == p.count("Resize") == 5
    assert f.count("Pad") == p.count("Pad")
    # Every Pad now reads an 8-bit tensor: no DequantizeLinear feeds a Pad.
    g = onnx.load(str(folded)).graph
    producer = {o: n.op_type for n in g.node for o in n.output}
    assert all(producer.get(n.input[0]) != "DequantizeLinear" for n in g.node if n.op_type == "Pad")
    assert f.count("DequantizeLinear") < p.count("DequantizeLinear") - 10
    meta = {m.key: m.value for m in onnx.load(str(folded)).metadata_props}
    assert meta["qdq_fold"] == "pads=11,resizes_quantized=5,resizes_as_expand=5"
    for seed in range(3):
        assert qdq_fold.max_output_difference(str(plain), str(folded), seed) == 0.0


def test_fold_leaves_a_float_model_unchanged_in_output(tmp_path):
    from edam_training import export, qdq_fold

    out = tmp_path / "f.onnx"
    export.main(["--random", "--height", "64", "--width", "96", "--encoder-width", "0.25", "--out", str(out)])
    # fold_file raises unless the outputs are identical; with no Q/DQ nothing is folded.
    counts = qdq_fold.fold_file(str(out), str(tmp_path / "g.onnx"))
    assert counts["pads"] == 0 and counts["resizes_quantized"] == 0


def test_weight_average_blends_parameters_copies_buffers_and_resumes(tmp_path):
    import argparse

    from edam_training import train as tr

    torch.manual_seed(0)
    model = tr.Model("stereo", 0.25)
    ema = tr.WeightAverage(model, decay=0.9)
    p0 = next(model.parameters()).detach().clone()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
        for b in model.buffers():
            b.fill_(3)
    # At step 1000 the ramp (1 + t) / (4 + t) is above 0.9: the decay itself applies.
    ema.update(model, 1000)
    a = next(ema.model.parameters())
    assert torch.allclose(a, 0.9 * p0 + 0.1 * (p0 + 1.0), atol=1e-6)
    assert all(torch.all(b == 3) for b in ema.model.buffers())
    # Early on the ramp keeps little of the initial weights: d = 2 / 5 at step 1.
    early = tr.WeightAverage(tr.Model("stereo", 0.25), decay=0.99)
    q0 = next(early.model.parameters()).detach().clone()
    early.update(model, 1)
    d = 2.0 / 5.0
    assert torch.allclose(next(early.model.parameters()), d * q0 + (1 - d) * next(model.parameters()), atol=1e-6)
    # A checkpoint holds the average for export and the raw weights for resuming.
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    args = argparse.Namespace(loss="stereo", encoder_width=0.25, train_frames="0:1", val_frames="1:2",
                              data=str(tmp_path), batch=1, lr=1e-4, height=64, width=96, crop_zoom=1.0,
                              colour="basic", smoothness=1e-3, extra_data=[], ema=0.9, lr_drop_at=1.0)
    state = {"step": 1000, "epoch": 0, "metres_per_unit": 0.05, "history": [], "train_seconds": 0.0}
    tr.save(str(tmp_path), "latest", model, opt, args, state, ema)
    exported = load_depth(str(tmp_path / "latest"))
    assert torch.allclose(next(exported.encoder.parameters()), a)
    model2 = tr.Model("stereo", 0.25)
    ema2 = tr.WeightAverage(model2, decay=0.9)
    tr.load_latest(str(tmp_path), model2, torch.optim.Adam(model2.parameters(), lr=1e-4), ema2)
    assert torch.allclose(next(model2.parameters()), next(model.parameters()))
    assert torch.allclose(next(ema2.model.parameters()), a)
