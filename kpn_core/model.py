"""KeypointNet and its orientation network (O-Net), readable top to bottom.

Both are stride-1, full-resolution stacks of dilated 3x3 convolutions, so a shift
of the input image shifts every output map by the same amount (translation
equivariance, paper Sec. 5). Keypoints are expectations under a spatial softmax:

    prob_i = softmax over all pixels of logit map i          (B, N, H, W)
    (u_i, v_i) = sum_pixels prob_i * pixel_grid               (B, N, 2), pixels
    z_i = sum_pixels prob_i * (depth map i + depth_offset)    (B, N), camera z

Pixel coordinates follow kpn_core.geometry: (0, 0) is the centre of the top-left pixel.

With ``cfg.stride`` s > 1 (the CPU-efficient network) the backbone runs on the image's
s x s pixel blocks folded into channels (:func:`to_backbone`) and its head maps are
upsampled bilinearly back to the input size (:func:`to_input_size`) before the softmax,
so everything downstream (keypoints, silhouette loss, confidence) sees input-size maps.
Equivariance then holds for shifts by multiples of s.

The O-Net is the paper's (:class:`OrientationNet`: the same backbone, two maps for where the
front and back project) or, with ``cfg.onet_kind = "classifier"``, a pyramid that scores the
flag itself (:class:`FlagClassifier`), which reports its score as front/back points too.
"""
from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import ModelConfig
from .geometry import pixel_grid


class DilatedBackbone(nn.Sequential):
    """conv3x3(dilation d, no bias) -> BatchNorm -> LeakyReLU, once per dilation, on the input
    folded by ``cfg.stride`` (:func:`to_backbone`): (B, C_in, H, W) -> (B, channels, H/s, W/s).

    The batch norm has a learned scale and shift (PyTorch's default), where the reference code's
    has a shift only; the scale is redundant with the next convolution, and it is what
    ``--trainable bn`` fine-tunes."""

    def __init__(self, in_channels: int, channels: int, cfg: ModelConfig):
        layers: list[nn.Module] = []
        folded = in_channels * cfg.stride**2
        for i, d in enumerate(cfg.dilations):
            layers += [
                nn.Conv2d(folded if i == 0 else channels, channels, 3, padding=d, dilation=d, bias=False),
                nn.BatchNorm2d(channels, eps=cfg.bn_eps, momentum=cfg.bn_momentum),
                nn.LeakyReLU(cfg.leaky_slope),
            ]
        super().__init__(*layers)
        self.stride = cfg.stride

    def forward(self, x: Tensor) -> Tensor:
        return super().forward(to_backbone(x, self.stride))


def to_backbone(x: Tensor, stride: int) -> Tensor:
    """(B, C, H, W) -> (B, C*s*s, H/s, W/s): each s x s block of pixels folded into channels
    (``F.pixel_unshuffle``; channel ``c*s*s + i*s + j`` holds pixel (i, j) of the block). Identity for s = 1."""
    return x if stride == 1 else F.pixel_unshuffle(x, stride)


def to_input_size(maps: Tensor, stride: int) -> Tensor:
    """(B, M, h, w) backbone-size maps -> (B, M, h*s, w*s), bilinear (identity for s = 1).

    With ``align_corners=False`` backbone pixel j sits at input pixel ``s*j + (s - 1)/2``,
    the centre of the block it was folded from (:func:`to_backbone`).
    """
    return maps if stride == 1 else F.interpolate(maps, scale_factor=stride, mode="bilinear", align_corners=False)


def spatial_softmax(logits: Tensor) -> Tensor:
    """Softmax over all pixels of each map.

    Args:
        logits: (B, N, H, W).
    Returns:
        (B, N, H, W) probabilities summing to 1 over (H, W), computed in float32.
    """
    B, N, H, W = logits.shape
    return F.softmax(logits.float().reshape(B, N, H * W), dim=-1).reshape(B, N, H, W)


def expected_uv(prob: Tensor) -> Tensor:
    """Expected pixel position under each map.

    Args:
        prob: (B, N, H, W) spatial distributions.
    Returns:
        (B, N, 2) (u, v) in pixels.
    """
    H, W = prob.shape[-2:]
    grid = pixel_grid(H, W, dtype=torch.float32, device=prob.device)  # (H, W, 2)
    # Outside autocast: in bf16 the expectation would round positions by up to ~0.1 px.
    with torch.autocast(prob.device.type, enabled=False):
        return torch.einsum("bnhw,hwc->bnc", prob.float(), grid)


class OrientationNet(nn.Module):
    """Predicts where the object's front (+1,0,0) and back (-1,0,0) points project.

    The flag is 1 where the front projects right of the back (larger u).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.stride = cfg.stride
        self.backbone = DilatedBackbone(3, cfg.onet_channels, cfg)
        self.head = nn.Conv2d(cfg.onet_channels, 2, 3, padding=1)

    def forward(self, image: Tensor) -> dict[str, Tensor]:
        """
        Args:
            image: (B, 3, H, W) RGB in [0, 1].
        Returns:
            dict with ``uv`` (B, 2, 2) front/back pixel positions, ``prob`` (B, 2, H, W)
            and ``flag`` (B,) float 0/1 (no gradient).
        """
        logits = self.head(self.backbone(image))
        prob = spatial_softmax(to_input_size(logits, self.stride))
        uv = expected_uv(prob)
        flag = flag_from_onet_uv(uv).detach()
        return {"uv": uv, "prob": prob, "flag": flag}


class FlagClassifier(nn.Module):
    """An O-Net that scores the orientation flag itself (``ModelConfig.onet_kind = "classifier"``).

    A plain pyramid: per width of ``cfg.onet_widths`` a stride-2 3x3 convolution and a 3x3
    one (each BatchNorm at PyTorch's defaults -> LeakyReLU 0.2), then the mean and the maximum
    of the last features over the image -> one linear score ``g``. The logit is
    ``g(x) - g(mirror(x))``: the mirror image of an input gets exactly the opposite flag, by
    construction rather than by a second pass at inference. Unlike the paper's points O-Net it
    sees the whole object at a coarse scale and is trained on the flag (binary cross-entropy),
    so it need not put front and back apart by pixels where they project close (nose-on,
    tail-on, from above; docs/results.md).

    Everything downstream reads an O-Net's front/back points, so the logit is also reported as
    two points on the image's middle row, ``FLAG_PX_PER_LOGIT`` pixels apart per unit of
    logit (:func:`logit_as_points`): their u order is the flag, their distance its margin.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        layers: list[nn.Module] = []
        c = 3
        for w in cfg.onet_widths:
            down, same = nn.Conv2d(c, w, 3, stride=2, padding=1, bias=False), nn.Conv2d(w, w, 3, padding=1, bias=False)
            for conv in (down, same):
                layers += [conv, nn.BatchNorm2d(w), nn.LeakyReLU(0.2)]
            c = w
        self.body = nn.Sequential(*layers)
        self.fc = nn.Linear(2 * c, 1)

    def score(self, image: Tensor) -> Tensor:
        """(B, 3, H, W) -> (B,) the score ``g`` (not antisymmetric; :meth:`forward` is)."""
        f = self.body(image)
        return self.fc(torch.cat([f.mean((2, 3)), f.amax((2, 3))], dim=1))[:, 0]

    def forward(self, image: Tensor) -> dict[str, Tensor]:
        """
        Args:
            image: (B, 3, H, W) RGB in [0, 1].
        Returns:
            dict with ``logit`` (B,) (> 0: flag 1), ``uv`` (B, 2, 2) its :func:`logit_as_points`
            and ``flag`` (B,) float 0/1 (no gradient).
        """
        B, _, H, W = image.shape
        g = self.score(torch.cat([image, image.flip(-1)])).float()
        logit = g[:B] - g[B:]
        return {"logit": logit, "uv": logit_as_points(logit, H, W), "flag": (logit > 0).float()}


FLAG_PX_PER_LOGIT = 4.0  # a classifier O-Net's points: pixels between front and back per unit of logit


def logit_as_points(logit: Tensor, height: int, width: int) -> Tensor:
    """(B,) flag logits -> (B, 2, 2) front/back pixels on the image's middle row, symmetric about
    its centre, ``FLAG_PX_PER_LOGIT * logit`` apart (front right of back where the logit is > 0).

    So :func:`flag_from_onet_uv`, :func:`mirror_averaged_uv` and every reader of an O-Net's
    margin ``u_front - u_back`` work on a classifier O-Net unchanged.
    """
    cu, cv = (width - 1) / 2, (height - 1) / 2
    half = 0.5 * FLAG_PX_PER_LOGIT * logit
    v = torch.full_like(logit, cv)
    return torch.stack([torch.stack([cu + half, v], -1), torch.stack([cu - half, v], -1)], dim=1)


def make_onet(cfg: ModelConfig) -> nn.Module | None:
    """The O-Net of ``cfg`` (None without one): :class:`OrientationNet` or :class:`FlagClassifier`."""
    if not cfg.use_onet:
        return None
    return FlagClassifier(cfg) if cfg.onet_kind == "classifier" else OrientationNet(cfg)


def onet_outputs(o: dict[str, Tensor]) -> dict[str, Tensor]:
    """An O-Net's outputs under the network's names: ``onet_uv`` (B, 2, 2), and a classifier
    O-Net's ``onet_logit`` (B,) (what :func:`kpn_core.losses.orientation_term` trains)."""
    return {"onet_uv": o["uv"], **({"onet_logit": o["logit"]} if "logit" in o else {})}


def flag_from_onet_uv(uv: Tensor) -> Tensor:
    """(B,) float 0/1 orientation flags of (B, 2, 2) O-Net front/back pixels: 1 where the front
    projects right of the back (the definition of :func:`kpn_core.geometry.orientation_flag`)."""
    return (uv[:, 0, 0] > uv[:, 1, 0]).float()


def mirror_averaged_uv(uv: Tensor, uv_mirrored: Tensor, width: int) -> Tensor:
    """O-Net points of images averaged with those of their left-right mirror images.

    A mirrored car faces the other way: its front and back points, mapped back into the
    original image (``u -> width - 1 - u``, pixel centres at integers), estimate the
    original's. The flag of the mean, ``u_front > u_back``, is the sign of
    ``m(x) - m(mirror(x))`` with ``m = u_front - u_back``, so the mirror image of an input
    gets exactly the opposite flag. What it buys depends on how noisy the O-Net is
    (benchmarks/onet_mirror.py; docs/results.md); it costs a second O-Net pass.

    Args:
        uv: (B, 2, 2) front and back (u, v) of the images.
        uv_mirrored: (B, 2, 2) the same of the mirrored images (``images.flip(-1)``).
        width: image width in pixels.
    Returns:
        (B, 2, 2).
    """
    back = torch.stack([(width - 1) - uv_mirrored[..., 0], uv_mirrored[..., 1]], dim=-1)
    return 0.5 * (uv + back)


def mirror_averaged_onet_uv(onet_uv: Callable[[Tensor], Tensor], images: Tensor) -> Tensor:
    """(B, 2, 2) :func:`mirror_averaged_uv` of ``onet_uv`` (images -> (B, 2, 2) front/back
    pixels) on (B, 3, H, W) images and their mirrors, in one call of batch 2B."""
    B, W = images.shape[0], images.shape[-1]
    uv = onet_uv(torch.cat([images, images.flip(-1)]))
    return mirror_averaged_uv(uv[:B], uv[B:], W)


class KeypointNet(nn.Module):
    """The keypoint network, conditioned on an orientation flag, plus its O-Net."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        # RGB plus one constant channel holding the orientation flag.
        self.backbone = DilatedBackbone(4, cfg.channels, cfg)
        self.logit_head = nn.Conv2d(cfg.channels, cfg.num_keypoints, 3, padding=1)
        self.depth_head = nn.Conv2d(cfg.channels, cfg.num_keypoints, 3, padding=1)
        self.onet = make_onet(cfg)

    def keypoints(self, image: Tensor, flag: Tensor) -> dict[str, Tensor]:
        """Keypoints for a given orientation flag.

        Args:
            image: (B, 3, H, W) RGB in [0, 1].
            flag: (B,) 0/1 orientation flags.
        Returns:
            dict with ``uv`` (B, N, 2) pixels, ``z`` (B, N) camera depth and
            ``prob`` (B, N, H, W).
        """
        B, _, H, W = image.shape
        flag_plane = flag.to(image.dtype).view(B, 1, 1, 1).expand(B, 1, H, W)
        s = self.cfg.stride
        feat = self.backbone(torch.cat([image, flag_plane], dim=1))
        prob = spatial_softmax(to_input_size(self.logit_head(feat), s))
        depth = to_input_size(self.depth_head(feat), s).float() + self.cfg.depth_offset
        with torch.autocast(image.device.type, enabled=False):
            z = (prob * depth).sum(dim=(-2, -1))
        return {
            "uv": expected_uv(prob),
            "z": z,
            "prob": prob,
        }

    def forward_mirrored_flag(self, image: Tensor) -> dict[str, Tensor]:
        """:meth:`forward` with the flag of the O-Net's :func:`mirror_averaged_onet_uv` (inference)."""
        if self.onet is None:
            raise ValueError("mirror averaging needs a model with an O-Net")
        uv = mirror_averaged_onet_uv(lambda x: self.onet(x)["uv"], image)
        flag = flag_from_onet_uv(uv)
        return {**self.keypoints(image, flag), "flag": flag, "onet_uv": uv}

    def forward(self, image: Tensor, flag: Tensor | None = None) -> dict[str, Tensor]:
        """Keypoints of a batch; the flag comes from the O-Net unless given.

        Args:
            image: (B, 3, H, W) RGB in [0, 1].
            flag: optional (B,) true orientation flags (training with ground truth).
        Returns:
            the :meth:`keypoints` dict, plus ``flag`` (B,) used, and when the O-Net
            ran, ``onet_uv`` (B, 2, 2) (and a classifier O-Net's ``onet_logit`` (B,)).
        """
        out: dict[str, Tensor] = {}
        if self.onet is not None:
            o = self.onet(image)
            out.update(onet_outputs(o))
            if flag is None:
                flag = o["flag"]
        if flag is None:  # no O-Net and no flag given: the flag channel is constant
            flag = torch.zeros(image.shape[0], device=image.device)
        out.update(self.keypoints(image, flag))
        out["flag"] = flag
        return out


def forward_pair(model: nn.Module, batch: dict[str, Tensor], true_flag: bool) -> tuple[dict, dict]:
    """Run both views of a batch through the network in one call.

    One forward of 2B images (rather than two of B) halves the kernel launches and
    keeps DistributedDataParallel to one forward per backward; so batch norm's training
    statistics are over both views together (the reference code normalises each view's B
    apart). Outputs are cast to float32 so that the losses get float32 tensors (under bf16
    autocast the heads' maps were computed in bf16).

    Returns:
        (out_a, out_b): KeypointNet output dicts with batch size B each.
    """
    images = torch.cat([batch["image_a"], batch["image_b"]])
    flag = torch.cat([batch["flag_a"], batch["flag_b"]]) if true_flag else None
    out = model(images, flag)
    B = batch["image_a"].shape[0]
    out = {k: v.float() for k, v in out.items()}
    return {k: v[:B] for k, v in out.items()}, {k: v[B:] for k, v in out.items()}
