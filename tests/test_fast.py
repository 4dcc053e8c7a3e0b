"""The fast inference paths against the eager float32 reference.

The model is :func:`kpn_core.fast.stand_in_model`: random weights with BatchNorm
statistics calibrated on real photographs (scikit-image's samples) and matched-filter
heads, so that keypoint maps are peaky on the first image (like a trained model's)
and multi-modal on the others (the case where low precision moves keypoints).
"""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from kpn_core.checkpoint import save_model
from kpn_core.cli import main as kpn_main
from kpn_core.config import ModelConfig
from kpn_core.export import OnnxKeypointNet
from kpn_core.fast import compile_for_inference, resolve_precision
from kpn_core.fused import (
    FastKeypointNet,
    batch_to_space,
    fold_batchnorm,
    keypoint_sensitivity_px,
    shift_coefficients,
    space_to_batch,
)
from kpn_core.model import mirror_averaged_uv, spatial_softmax
from kpn_core.photos import CALIBRATION_PHOTOS, SAMPLE_PHOTOS, sample_photos
from kpn_core.testing import stand_in_model

PHOTOS = tuple(p for p in SAMPLE_PHOTOS if p not in CALIBRATION_PHOTOS)  # the bf16 guard calibrates on the others


def photos(size: int, names=PHOTOS) -> torch.Tensor:
    return sample_photos(size, tuple(names))


@pytest.fixture(scope="module")
def paper128():
    """(model, images, eager reference outputs) for the paper network at 128 px."""
    images = photos(128)
    model = stand_in_model(ModelConfig.paper(), images[:4])
    ref = compile_for_inference(model, "cpu", "fp32")(images)
    return model, images, ref


@pytest.fixture(scope="module")
def bf16_net(paper128):
    """The guarded bf16 graph of the paper128 model (its guard calibrated on other photographs)."""
    return FastKeypointNet(paper128[0], torch.bfloat16)


def max_uv_diff(a: dict, b: dict) -> torch.Tensor:
    """(B,) max keypoint difference per image, pixels."""
    return (a["uv"] - b["uv"]).abs().amax(dim=(1, 2))


@pytest.mark.parametrize("conv_bias", [True, False])
def test_fold_batchnorm_equals_conv_then_bn(conv_bias):
    torch.manual_seed(0)
    conv = nn.Conv2d(5, 7, 3, padding=2, dilation=2, bias=conv_bias).double()
    bn = nn.BatchNorm2d(7, eps=1e-3).double().eval()
    with torch.no_grad():
        bn.running_mean.normal_()
        bn.running_var.uniform_(0.2, 3.0)
        bn.weight.normal_()
        bn.bias.normal_()
    x = torch.randn(2, 5, 11, 13, dtype=torch.float64)
    w, b = fold_batchnorm(conv, bn)
    assert w.dtype == b.dtype == torch.float32 and not w.requires_grad
    got = F.conv2d(x, w.double(), b.double(), padding=2, dilation=2)
    torch.testing.assert_close(got, bn(conv(x)), rtol=1e-6, atol=1e-6)  # float32 weights
    # The hand-written fold it replaced: scale = gamma / sqrt(var + eps), w * scale, beta + (b - mean) * scale.
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    old_b = bn.bias - bn.running_mean * scale + (conv.bias * scale if conv_bias else 0)
    torch.testing.assert_close(w, (conv.weight * scale.view(-1, 1, 1, 1)).float(), rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(b, old_b.float(), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("d,k", [(8, 8), (16, 8), (4, 4), (8, 2)])
def test_dilated_conv_on_polyphase_subimages_is_exact(d, k):
    torch.manual_seed(0)
    x = torch.randn(2, 6, 32, 48)
    w = torch.randn(5, 6, 3, 3)
    direct = F.conv2d(x, w, padding=d, dilation=d)
    sub = space_to_batch(x, k)
    assert sub.shape == (2 * k * k, 6, 32 // k, 48 // k)
    torch.testing.assert_close(sub[k * k + 1 * k + 0], x[1, :, 1::k, 0::k])  # sub-image (b=1, i=1, j=0)
    tiled = batch_to_space(F.conv2d(sub, w, padding=d // k, dilation=d // k), k)
    torch.testing.assert_close(tiled, direct, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(batch_to_space(space_to_batch(x, k), k), x, rtol=0, atol=0)


@pytest.mark.slow
def test_fp32_fast_matches_eager(paper128):
    model, images, ref = paper128
    assert (ref["uv"] - 63.5).norm(dim=-1).amax(dim=1).min() > 10  # not all keypoints at the image centre
    out = compile_for_inference(model, "cpu", "fp32-fast")(images)
    assert max_uv_diff(out, ref).max() < 1e-2
    torch.testing.assert_close(out["z"], ref["z"], rtol=0, atol=1e-3)
    torch.testing.assert_close(out["flag"], ref["flag"], rtol=0, atol=0)


@pytest.mark.parametrize(
    "size,kw",
    [
        (100, {}),  # 100 px is not a multiple of the tile: the direct dilated path runs
        (64, {"fuse": False}),  # plain conv + LeakyReLU on polyphase tiles: the code CUDA runs
        (64, {"tile": 0, "fuse": False}),  # the graph ONNX exports
        (64, {"stride": 2}),  # the strided network: folded input, upsampled head maps
        (64, {"stride": 2, "onet_kind": "classifier"}),  # the O-Net that scores the flag itself
    ],
)
def test_fast_path_variants_match_eager(size, kw):
    images = photos(size, PHOTOS[:2])
    cfg = ModelConfig.small(stride=kw.pop("stride", 1), onet_kind=kw.pop("onet_kind", "points"))
    model = stand_in_model(cfg, images)
    ref = compile_for_inference(model, "cpu", "fp32")(images)
    out = compile_for_inference(model, "cpu", "fp32-fast", **kw)(images)
    assert max_uv_diff(out, ref).max() < 1e-2
    torch.testing.assert_close(out["flag"], ref["flag"], rtol=0, atol=0)


def test_bf16_within_half_pixel_of_eager(paper128, bf16_net):
    model, images, ref = paper128
    net = bf16_net
    with torch.inference_mode():
        out = net(images)
    assert max_uv_diff(out, ref).max() <= 0.5
    torch.testing.assert_close(out["flag"], ref["flag"], rtol=0, atol=0)
    torch.testing.assert_close(out["z"], ref["z"], rtol=0.02, atol=0)  # bf16 depth maps: about 1 %
    # The guard must not hide bf16: on the peaky first image bf16 itself is used and close.
    bare = FastKeypointNet(model, torch.bfloat16, guard_px=0.0)
    with torch.inference_mode():
        first = bare(images[:1])
        net(images[:1])
    assert net.last_rechecks["keypoints"] == 0
    assert max_uv_diff(first, ref)[0] <= 0.05


def test_guard_estimate_catches_every_keypoint_bf16_moves_too_far(paper128, bf16_net):
    """Maps where bare bf16 moves a keypoint by more than guard_px have estimates above it."""
    model, images, ref = paper128
    bare = FastKeypointNet(model, torch.bfloat16, guard_px=0.0)
    with torch.inference_mode():
        out = bare(images)
        B, _, H, W = images.shape
        x = torch.cat([images, out["flag"].view(B, 1, 1, 1).expand(B, 1, H, W)], dim=1)
        maps = bare.maps(x.bfloat16().contiguous(memory_format=torch.channels_last))
    N = model.cfg.num_keypoints
    guarded = bf16_net
    assert 0 < guarded.shift_coef < 1
    est = keypoint_sensitivity_px(spatial_softmax(maps[:, :N]), maps[:, :N], guarded.shift_coef)  # (B, N)
    err = (out["uv"] - ref["uv"]).abs().amax(dim=-1)  # (B, N)
    far = err > guarded.guard_px
    assert far.any()  # bare bf16 does move some keypoints here (else this test shows nothing)
    assert (est[far] > guarded.guard_px).all()


def test_shift_coefficient_of_identical_maps_is_zero_and_narrow_maps_are_left_out():
    torch.manual_seed(0)
    maps = torch.randn(2, 6, 16, 16)
    maps[1, 0] = -1e4
    maps[1, 0, 3, 3] = 0.0  # a delta map: left out
    coef = shift_coefficients(maps, maps.clone(), num_keypoints=3)
    assert coef.numel() == 5
    torch.testing.assert_close(coef, torch.zeros(5), rtol=0, atol=1e-6)


def test_sensitivity_of_a_delta_map_is_zero_and_of_two_modes_is_half_their_distance():
    logits = torch.full((1, 2, 16, 16), -1e4)
    logits[0, 0, 5, 7] = 0.0  # one mode
    logits[0, 1, 2, 2] = logits[0, 1, 2, 12] = 0.0  # two equal modes 10 px apart
    prob = spatial_softmax(logits)
    bound = keypoint_sensitivity_px(prob, logits, shift_coef=1.0) / logits.flatten(2).std(dim=-1)
    torch.testing.assert_close(bound, torch.tensor([[0.0, 5.0]]), rtol=0, atol=1e-4)


def test_flag_recheck_recomputes_ambiguous_samples_in_fp32(paper128):
    model, images, ref = paper128
    net = FastKeypointNet(model, torch.bfloat16, flag_margin_px=1e6, guard_px=0.0)  # every sample is "ambiguous"
    with torch.inference_mode():
        out = net(images)
    assert net.last_rechecks["flag"] == len(images)
    torch.testing.assert_close(out["flag"], ref["flag"], rtol=0, atol=0)


def test_fp32_is_the_eager_model_and_precisions_are_validated(paper128):
    model, images, _ = paper128
    with torch.inference_mode():
        eager = model(images[:2])
    out = compile_for_inference(model, "cpu", "fp32")(images[:2])
    assert torch.equal(out["uv"], eager["uv"]) and torch.equal(out["flag"], eager["flag"])
    assert resolve_precision("bf16", torch.device("cpu")) == "bf16"  # "auto": tests/test_hardware.py
    with pytest.raises(ValueError, match="'fp64'"):
        compile_for_inference(model, "cpu", "fp64")
    with pytest.raises(ValueError, match=r"\(3, 128, 128\)"):
        compile_for_inference(model, "cpu", "fp32-fast")(images[0])


def test_mirror_averaged_uv_of_a_mirror_exact_onet_is_its_own_output():
    uv = torch.tensor([[[10.0, 5.0], [50.0, 7.0]], [[3.0, 60.0], [0.0, 0.0]]])  # (B, front/back, u/v)
    on_mirror = torch.stack([63.0 - uv[..., 0], uv[..., 1]], dim=-1)  # the same points seen in the mirror image
    assert torch.equal(mirror_averaged_uv(uv, on_mirror, 64), uv)
    assert torch.equal(mirror_averaged_uv(uv, uv, 64)[..., 0], torch.full((2, 2), 31.5))  # no evidence: centre


def test_mirror_averaged_flag_is_opposite_on_mirrored_images_and_fast_matches_eager():
    images = photos(64, PHOTOS[:4])
    model = stand_in_model(ModelConfig.small(), images)
    eager = compile_for_inference(model, "cpu", "fp32", onet_mirror=True)
    a, b = eager(images), eager(images.flip(-1))

    def margin(out):
        return out["onet_uv"][:, 0, 0] - out["onet_uv"][:, 1, 0]

    # A mirrored image is the same evidence read the other way: the margin negates, the flag flips.
    torch.testing.assert_close(margin(b), -margin(a), rtol=0, atol=1e-4)
    clear = margin(a).abs() > 1e-3
    assert clear.sum() >= 3 and torch.equal(b["flag"][clear], 1.0 - a["flag"][clear])
    # Only the flag's evidence changes: with the same flag, the keypoints are the plain model's.
    plain = compile_for_inference(model, "cpu", "fp32")(images)
    same = a["flag"] == plain["flag"]
    assert same.any() and max_uv_diff({"uv": a["uv"][same]}, {"uv": plain["uv"][same]}).max() < 1e-5
    out = compile_for_inference(model, "cpu", "fp32-fast", onet_mirror=True)(images)
    assert max_uv_diff(out, a).max() < 1e-2 and torch.equal(out["flag"], a["flag"])
    torch.testing.assert_close(out["onet_uv"], a["onet_uv"], rtol=0, atol=1e-2)
    with pytest.raises(ValueError, match="onnx"):
        compile_for_inference(model, "cpu", "onnx", onet_mirror=True)
    no_onet = stand_in_model(ModelConfig.small(use_onet=False), images)
    with pytest.raises(ValueError, match="needs a model with an O-Net"):
        compile_for_inference(no_onet, "cpu", "fp32", onet_mirror=True)


def test_onnx_export_runs_in_onnxruntime_and_matches_eager(tmp_path):
    images = photos(64, PHOTOS[:3])
    model = stand_in_model(ModelConfig.small(), images)
    path = save_model(tmp_path / "model", model)
    out = tmp_path / "kpn.onnx"
    assert kpn_main(["export", str(path), "--onnx", str(out)]) == 0
    assert kpn_main(["export", str(path), "--onnx", str(out)]) == 2  # exists, no --force
    ref = compile_for_inference(model, "cpu", "fp32")(images)
    session = OnnxKeypointNet(out)
    got = session(images)
    assert max_uv_diff(got, ref).max() < 1e-2
    torch.testing.assert_close(got["flag"], ref["flag"], rtol=0, atol=0)
    # Dynamic axes: another batch size and image size run without re-export.
    odd = photos(48, PHOTOS[:1])
    reference = compile_for_inference(model, "cpu", "fp32")(odd)["uv"]
    torch.testing.assert_close(session(odd)["uv"], reference, rtol=0, atol=1e-2)


def test_onnx_export_of_a_strided_model_runs_at_other_multiples_of_its_stride(tmp_path):
    cfg = ModelConfig.small(stride=2, image_size=32, channels=8, onet_channels=4, num_keypoints=4)
    images = photos(32, PHOTOS[:2])
    model = stand_in_model(cfg, images)
    path = save_model(tmp_path / "model", model)
    out = tmp_path / "kpn.onnx"
    assert kpn_main(["export", str(path), "--onnx", str(out), "--image-size", "33"]) == 2  # not a multiple of 2
    assert kpn_main(["export", str(path), "--onnx", str(out)]) == 0
    session = OnnxKeypointNet(out)
    for size in (32, 48):
        im = photos(size, PHOTOS[:2])
        ref = compile_for_inference(model, "cpu", "fp32")(im)
        assert max_uv_diff(session(im), ref).max() < 1e-2
