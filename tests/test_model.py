"""The strided network's map geometry (kpn_core.model.to_backbone, to_input_size), in closed form."""
from __future__ import annotations

import math

import pytest
import torch

from kpn_core.config import ModelConfig, check_model_config
from kpn_core.losses import orientation_term
from kpn_core.model import (
    FLAG_PX_PER_LOGIT,
    KeypointNet,
    expected_uv,
    flag_from_onet_uv,
    mirror_averaged_uv,
    spatial_softmax,
    to_backbone,
    to_input_size,
)


@pytest.mark.parametrize("s", [2, 4])
def test_a_backbone_pixel_sits_at_the_centre_of_its_input_block(s):
    """A sharp peak at backbone pixel (row 3, column 5), upsampled, has its expectation at input
    pixel (s*5 + (s-1)/2, s*3 + (s-1)/2): the centre of the s x s block folded into it."""
    logits = torch.full((1, 1, 8, 8), -60.0)
    logits[0, 0, 3, 5] = 60.0
    uv = expected_uv(spatial_softmax(to_input_size(logits, s)))[0, 0]
    centre = torch.tensor([s * 5 + (s - 1) / 2, s * 3 + (s - 1) / 2])
    torch.testing.assert_close(uv, centre, rtol=0, atol=1e-4)


def test_folding_puts_each_block_into_channels_in_pixel_unshuffle_order():
    x = torch.arange(2 * 4 * 4, dtype=torch.float32).reshape(1, 2, 4, 4)
    y = to_backbone(x, 2)  # (1, 8, 2, 2)
    assert y.shape == (1, 8, 2, 2)
    for c in range(2):
        for i in range(2):
            for j in range(2):
                assert torch.equal(y[0, c * 4 + i * 2 + j], x[0, c, i::2, j::2])


def test_strided_network_gives_input_size_maps_and_pixel_keypoints():
    cfg = ModelConfig.small(stride=2, num_keypoints=5)
    out = KeypointNet(cfg).eval()(torch.rand(3, 3, 64, 64))
    assert out["prob"].shape == (3, 5, 64, 64)
    assert out["uv"].shape == (3, 5, 2) and out["z"].shape == (3, 5) and out["onet_uv"].shape == (3, 2, 2)
    torch.testing.assert_close(out["prob"].sum(dim=(-2, -1)), torch.ones(3, 5))


@pytest.mark.parametrize("stride", [0, 3, 16])
def test_a_stride_that_does_not_divide_the_image_is_refused(stride):
    with pytest.raises(ValueError, match=r"stride must be in \[1, 8\] and divide image_size 64"):
        check_model_config(ModelConfig.small(stride=stride))


# ----------------------------------------------------------------------------- the classifier O-Net


def _classifier(seed: int = 0) -> KeypointNet:
    torch.manual_seed(seed)
    model = KeypointNet(ModelConfig.small(onet_kind="classifier", onet_widths=(8, 16, 16)))
    model.train()(torch.rand(8, 3, 64, 64))  # non-trivial BatchNorm statistics
    return model.eval()


def test_the_classifier_onet_gives_a_mirror_image_the_opposite_flag():
    onet = _classifier().onet
    x = torch.rand(6, 3, 64, 64)
    o, m = onet(x), onet(x.flip(-1))
    torch.testing.assert_close(m["logit"], -o["logit"], rtol=0, atol=1e-5)
    assert torch.equal(m["flag"], 1 - o["flag"]) and 0 < o["flag"].sum() < 6  # both flags occur
    # its points carry the flag and the logit: u order, and FLAG_PX_PER_LOGIT px per unit apart
    assert torch.equal(flag_from_onet_uv(o["uv"]), o["flag"])
    torch.testing.assert_close(o["uv"][:, 0, 0] - o["uv"][:, 1, 0], FLAG_PX_PER_LOGIT * o["logit"])
    torch.testing.assert_close(o["uv"][..., 1], torch.full((6, 2), 31.5))
    # mirror averaging (Detector(onet_mirror=True)) leaves an antisymmetric O-Net's points as they are
    torch.testing.assert_close(mirror_averaged_uv(o["uv"], m["uv"], 64), o["uv"])


def test_the_keypoint_network_sees_the_classifier_flag_and_logits_reach_the_loss():
    model = _classifier()
    x = torch.rand(4, 3, 64, 64)
    out = model(x)
    assert torch.equal(out["flag"], model.onet(x)["flag"]) and out["onet_logit"].shape == (4,)
    a, b = {k: v[:2] for k, v in out.items()}, {k: v[2:] for k, v in out.items()}
    true = (out["onet_logit"] > 0).float()  # the classifier's own flags: a small loss, below log 2 for each view
    batch = {"flag_a": true[:2], "flag_b": true[2:]}
    loss = orientation_term(a, b, batch, (64, 64))
    assert 0 < loss.item() < 2 * math.log(2)
    assert orientation_term(a, b, {"flag_a": 1 - true[:2], "flag_b": 1 - true[2:]}, (64, 64)).item() > loss.item()


def test_onet_kind_and_widths_are_validated():
    with pytest.raises(ValueError, match="onet_kind"):
        check_model_config(ModelConfig(onet_kind="heatmap"))
    with pytest.raises(ValueError, match="onet_widths"):
        check_model_config(ModelConfig(onet_widths=()))
