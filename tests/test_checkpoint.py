"""Starting a run from a smaller size's model: its filters dilated (kpn_core.checkpoint.dilation_scale)
or its input strided (kpn_core.checkpoint.stride_scale).

Oracle: the source network itself. On an image upsampled f times (nearest), a 3x3 convolution
dilated f*d reads at the pixels (f*i, f*j) exactly the taps the source's dilation-d convolution
reads at (i, j), zero padding included; BN (eval) and LeakyReLU are pointwise. So the dilated
backbone's features at those pixels must equal the source's everywhere, to float precision.
"""
from __future__ import annotations

import dataclasses

import pytest
import torch
import torch.nn.functional as F

from kpn_core.checkpoint import (
    dilation_scale,
    load_initial_weights,
    load_model,
    load_pretrained_onet,
    save_model,
    stride_scale,
)
from kpn_core.config import ModelConfig
from kpn_core.model import KeypointNet


def _source() -> KeypointNet:
    torch.manual_seed(0)
    model = KeypointNet(ModelConfig(image_size=16, num_keypoints=4, channels=8, dilations=(1, 2, 4), onet_channels=4))
    for m in model.modules():  # non-trivial BN statistics, so eval-mode BN is not the identity
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    return model.eval()


def _scaled(cfg: ModelConfig, f: int) -> ModelConfig:
    return dataclasses.replace(cfg, image_size=cfg.image_size * f, dilations=tuple(d * f for d in cfg.dilations))


@pytest.mark.parametrize("f", [2, 3])
def test_dilated_backbone_on_an_upsampled_image_equals_the_source(tmp_path, f):
    source = _source()
    path = save_model(tmp_path / "small", source)
    target = KeypointNet(_scaled(source.cfg, f))
    load_initial_weights(target, path)
    target.eval()
    image = torch.rand(2, 3, 16, 16)
    with_flag = torch.cat([image, torch.ones(2, 1, 16, 16)], dim=1)  # the keypoint backbone also sees the flag
    up = lambda x: F.interpolate(x, scale_factor=f, mode="nearest")  # noqa: E731
    with torch.no_grad():
        assert torch.allclose(target.backbone(up(with_flag))[:, :, ::f, ::f], source.backbone(with_flag), atol=1e-5)
        assert torch.allclose(target.onet.backbone(up(image))[:, :, ::f, ::f], source.onet.backbone(image), atol=1e-5)


def test_dilation_scale_accepts_only_the_exact_scaling():
    cfg = _source().cfg
    assert dilation_scale(cfg, _scaled(cfg, 2)) == 2
    assert dilation_scale(cfg, cfg) is None  # the same network is not a rescaling
    assert dilation_scale(cfg, dataclasses.replace(cfg, image_size=32)) is None  # dilations not scaled
    assert dilation_scale(cfg, dataclasses.replace(_scaled(cfg, 2), channels=16)) is None
    assert dilation_scale(cfg, dataclasses.replace(cfg, image_size=24, dilations=(2, 3, 6))) is None  # not an integer


def test_a_size_change_without_dilated_filters_names_the_dilations_to_give(tmp_path):
    source = _source()
    path = save_model(tmp_path / "small", source)
    target = KeypointNet(dataclasses.replace(source.cfg, image_size=32))
    hint = r"--dilations 2,4,8, or keep them \(--dilations 1,2,4\) and stride the input: --stride 2\)"
    with pytest.raises(ValueError, match=r"differs from this run's in image_size .*" + hint):
        load_initial_weights(target, path)


def test_a_pretrained_onet_must_have_this_runs_dilations_or_their_dilated_form(tmp_path):
    source = _source()
    path = save_model(tmp_path / "small", source)
    dilated = KeypointNet(_scaled(source.cfg, 2))
    load_pretrained_onet(dilated, path)  # a 16 px O-Net's filters, dilated for 32 px
    theirs = source.onet.state_dict()
    assert all(torch.equal(t, theirs[k]) for k, t in dilated.onet.state_dict().items())
    assert not any(p.requires_grad for p in dilated.onet.parameters())
    other = KeypointNet(dataclasses.replace(source.cfg, dilations=(2, 4, 8)))  # same weight shapes, other dilations
    mismatch = r"its O-Net \(channels 4, dilations \[1, 2, 4\], stride 1 at 16 px\) does not match"
    with pytest.raises(ValueError, match=mismatch):
        load_pretrained_onet(other, path)


def test_a_classifier_onet_run_starts_from_a_points_models_keypoint_network(tmp_path):
    source = _source()
    path = save_model(tmp_path / "points", source)
    target = KeypointNet(dataclasses.replace(source.cfg, onet_kind="classifier", onet_widths=(4, 8)))
    fresh = {k: v.clone() for k, v in target.onet.state_dict().items()}
    load_initial_weights(target, path)
    theirs = source.state_dict()
    kept = {k: v for k, v in target.state_dict().items() if not k.startswith("onet.")}
    assert kept and all(torch.equal(v, theirs[k]) for k, v in kept.items())  # the keypoint network, exactly
    assert all(torch.equal(v, fresh[k]) for k, v in target.onet.state_dict().items())  # the O-Net as initialised
    # the model file keeps the kind, and a points run cannot take its O-Net
    saved = save_model(tmp_path / "classifier", target)
    loaded, _ = load_model(saved)
    assert loaded.cfg.onet_kind == "classifier" and type(loaded.onet).__name__ == "FlagClassifier"
    with pytest.raises(ValueError, match=r"its O-Net \(classifier, widths \[4, 8\]\) is not this model's \(points"):
        load_pretrained_onet(KeypointNet(source.cfg), saved)
    # any other difference is still refused
    with pytest.raises(ValueError, match="differs from this run's in"):
        load_initial_weights(KeypointNet(dataclasses.replace(target.cfg, channels=16)), path)


@pytest.mark.parametrize("f", [2, 4])
def test_strided_backbone_equals_the_source_on_the_block_means(tmp_path, f):
    """Oracle: the source's backbone on the f x f average-pooled image (pooling is linear, so the
    folded first layer with every block pixel weighed 1/(f*f) computes exactly the source's)."""
    source = _source()
    path = save_model(tmp_path / "small", source)
    target = KeypointNet(dataclasses.replace(source.cfg, image_size=16 * f, stride=f))
    load_initial_weights(target, path)
    target.eval()
    image = torch.rand(2, 3, 16 * f, 16 * f)
    with_flag = torch.cat([image, torch.ones(2, 1, 16 * f, 16 * f)], dim=1)
    pooled = lambda x: F.avg_pool2d(x, f)  # noqa: E731
    with torch.no_grad():
        got = target.backbone(with_flag)  # the backbone folds its input itself
        assert torch.allclose(got, source.backbone(pooled(with_flag)), atol=1e-5)
        got = target.onet.backbone(image)
        assert torch.allclose(got, source.onet.backbone(pooled(image)), atol=1e-5)
        assert torch.equal(target.logit_head.weight, source.logit_head.weight)


def test_stride_scale_accepts_only_the_exact_scaling():
    cfg = _source().cfg
    assert stride_scale(cfg, dataclasses.replace(cfg, image_size=32, stride=2)) == 2
    assert stride_scale(cfg, cfg) is None
    assert stride_scale(cfg, dataclasses.replace(cfg, image_size=32)) is None  # larger input, not strided
    assert stride_scale(cfg, dataclasses.replace(cfg, image_size=32, stride=4)) is None  # strided 4x for 2x
    assert stride_scale(cfg, dataclasses.replace(_scaled(cfg, 2), stride=2)) is None  # dilated as well
    strided = dataclasses.replace(cfg, image_size=32, stride=2)  # a strided source's blocks do not carry over
    assert stride_scale(strided, dataclasses.replace(cfg, image_size=64, stride=4)) is None
    assert dilation_scale(strided, dataclasses.replace(_scaled(strided, 2), stride=2)) is None
