"""Helpers for tests and benchmarks: a deterministic stand-in for a trained network.

Not used by the library itself.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import ModelConfig
from .model import KeypointNet, OrientationNet


def stand_in_model(cfg: ModelConfig, images: Tensor, seed: int = 0, sharpness: float = 40.0) -> KeypointNet:
    """A deterministic stand-in for a trained KeypointNet, to time and check inference paths.

    A freshly initialised network has BatchNorm statistics (0, 1) that do not fit its
    activations and nearly flat logit maps whose expectations sit at the image centre,
    which would hide any low-precision error. Here the BatchNorm statistics are
    calibrated on ``images`` (as training sets them) and each logit head (keypoints and
    O-Net) becomes a matched filter: map i scores every pixel's 3x3 feature patch
    against the patch at a random pixel p_i of ``images[0]``, scaled so that p_i scores
    ``sharpness`` above the mean. On ``images[0]`` the maps are peaky at p_i, like a
    trained model's; on other images they respond wherever the features look alike,
    often at several places (the hard case for low precision).

    Args:
        cfg: network shape.
        images: (B, 3, H, W) RGB in [0, 1], a few real-looking images.
        seed: weight and p_i seed (the global RNG state is left untouched).
        sharpness: logit of p_i above the mean patch.
    Returns:
        the model in eval mode, on the CPU.
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = KeypointNet(cfg)
        B, _, H, W = images.shape
        h, w = H // cfg.stride, W // cfg.stride  # the backbone's map size
        picks = torch.stack(
            [
                torch.randint(h // 8, h - h // 8, (cfg.num_keypoints + 2,)),
                torch.randint(w // 8, w - w // 8, (cfg.num_keypoints + 2,)),
            ],
            1,
        )
    bns = [m for m in model.modules() if isinstance(m, nn.BatchNorm2d)]
    with torch.no_grad():
        for bn in bns:  # cumulative average over the calibration batch
            bn.reset_running_stats()
            bn.momentum = None
        model.train()(images)
        for bn in bns:
            bn.momentum = cfg.bn_momentum
        model.eval()
        first = images[:1]
        if model.onet is not None:
            if isinstance(model.onet, OrientationNet):  # a classifier O-Net's flag varies with the image already
                _matched_filter(model.onet.head, model.onet.backbone(first), picks[-2:], sharpness)
            flag = model.onet(first)["flag"]
        else:
            flag = torch.zeros(1)
        feat = model.backbone(torch.cat([first, flag.view(1, 1, 1, 1).expand(1, 1, H, W)], dim=1))
        _matched_filter(model.logit_head, feat, picks[: cfg.num_keypoints], sharpness)
    return model


def _matched_filter(head: nn.Conv2d, feat: Tensor, picks: Tensor, sharpness: float) -> None:
    """Set a 3x3 head so that output map i is ``sharpness`` * <patch - mean, patch_i - mean> / |patch_i - mean|^2.

    Args:
        head: conv with C_in = C, C_out = len(picks), 3x3, padding 1.
        feat: (1, C, H, W) features.
        picks: (N, 2) (row, column) pixels.
    """
    C, W = feat.shape[1], feat.shape[-1]
    cols = F.unfold(feat, 3, padding=1)[0]  # (9C, HW), ordered like the conv weight (C, 3, 3)
    mean = cols.mean(dim=1)
    a = cols[:, picks[:, 0] * W + picks[:, 1]].T - mean  # (N, 9C)
    w = sharpness * a / (a * a).sum(dim=1, keepdim=True)
    head.weight.copy_(w.reshape(-1, C, 3, 3))
    head.bias.copy_(-(w @ mean))
