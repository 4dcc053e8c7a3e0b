"""The strided network's map geometry (kpn_core.model.to_backbone, to_input_size), in closed form."""
from __future__ import annotations

import pytest
import torch

from kpn_core.config import ModelConfig, check_model_config
from kpn_core.model import KeypointNet, expected_uv, spatial_softmax, to_backbone, to_input_size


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
