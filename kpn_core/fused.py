"""The fast inference graph of a trained KeypointNet (:class:`FastKeypointNet`).

It computes what the model computes, faster:

* BatchNorm is folded into the preceding convolution (eval statistics), the logit and
  depth heads are merged into one convolution, activations are channels_last. A strided
  network (``cfg.stride`` > 1) folds its input and upsamples its head maps as the eager
  model does (:func:`kpn_core.model.to_backbone`, :func:`kpn_core.model.to_input_size`).
* On CPU each convolution and its LeakyReLU run as one oneDNN primitive (post-op), so
  the activation is applied while the output is still in cache.
* Runs of layers whose dilations are multiples of ``tile`` execute on the tile x tile
  polyphase sub-images of the feature map (space-to-batch, as TensorFlow's atrous
  convolution does): a dilation-d convolution of the image is a dilation-d/tile
  convolution of each sub-image, zero padding included, whenever tile divides H and W.
  oneDNN runs large dilations far below its dense speed (measured on this project's
  2-core Xeon, 64 channels, 128 px, bf16: 0.7 ms at dilation 1, 2.3 ms at dilation 16);
  on 16 x 16 sub-images the dilation-8 and -16 layers run at dense speed or better.
* Low precision can flip the orientation flag when the O-Net's front and back points
  nearly coincide in u, which would mirror every keypoint. Samples whose margin
  |u_front - u_back| is below ``flag_margin_px`` get their flag recomputed in float32.
* Where a keypoint map has several distant, nearly equal modes, any small logit
  perturbation moves its expectation by pixels. Samples whose estimated shift
  (:func:`keypoint_sensitivity_px`, calibrated per model) exceeds ``guard_px`` are
  recomputed in float32, so that the fast path stays within 0.5 px of the reference.
"""

from __future__ import annotations

import copy
import logging

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.nn.utils.fusion import fuse_conv_bn_weights

from .geometry import pixel_grid
from .model import (
    DilatedBackbone,
    FlagClassifier,
    KeypointNet,
    OrientationNet,
    expected_uv,
    flag_from_onet_uv,
    mirror_averaged_onet_uv,
    spatial_softmax,
    to_backbone,
    to_input_size,
)
from .photos import CALIBRATION_PHOTOS, sample_photos

logger = logging.getLogger(__name__)

DEFAULT_TILE = 8
DEFAULT_FLAG_MARGIN_PX = 1.0
DEFAULT_GUARD_PX = 0.25  # half the 0.5 px budget: the estimate is first order
# The keypoint guard's shift coefficient is measured per model when the fast path is
# built (FastKeypointNet.calibrate_shift_coef): median over maps, times this margin
# (maps of other images differ), and at least MIN_SHIFT_COEF.
SHIFT_COEF_SAFETY = 3.0
MIN_SHIFT_COEF = 0.002


def fold_batchnorm(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> tuple[Tensor, Tensor]:
    """Weights of the single convolution equal to ``bn(conv(x))`` with running statistics.

    PyTorch's own fold (``torch.nn.utils.fusion.fuse_conv_bn_weights``), in float32.

    Returns:
        weight (C_out, C_in, kh, kw) and bias (C_out,), float32.
    """
    def f32(t: Tensor | None) -> Tensor | None:
        return None if t is None else t.detach().float()

    mean, var, gamma, beta = f32(bn.running_mean), f32(bn.running_var), f32(bn.weight), f32(bn.bias)
    w, b = fuse_conv_bn_weights(f32(conv.weight), f32(conv.bias), mean, var, bn.eps, gamma, beta)
    return w.detach(), b.detach()


def space_to_batch(x: Tensor, k: int) -> Tensor:
    """Split feature maps into their k x k polyphase sub-images.

    Args:
        x: (B, C, H, W) with H and W divisible by k.
    Returns:
        (B * k * k, C, H / k, W / k), channels_last in memory; sub-image ``b*k*k + i*k + j``
        holds pixels ``x[b, :, i::k, j::k]``.
    """
    B, C, H, W = x.shape
    y = x.permute(0, 2, 3, 1).reshape(B, H // k, k, W // k, k, C)  # (B, h, i, w, j, C)
    y = y.permute(0, 2, 4, 1, 3, 5).reshape(B * k * k, H // k, W // k, C)  # (B*k*k, h, w, C)
    return y.permute(0, 3, 1, 2)


def batch_to_space(y: Tensor, k: int) -> Tensor:
    """Inverse of :func:`space_to_batch`: (B * k * k, C, h, w) -> (B, C, h * k, w * k), channels_last."""
    N, C, h, w = y.shape
    x = y.permute(0, 2, 3, 1).reshape(N // (k * k), k, k, h, w, C)  # (B, i, j, h, w, C)
    x = x.permute(0, 3, 1, 4, 2, 5).reshape(N // (k * k), h * k, w * k, C)  # (B, h, i, w, j, C)
    return x.permute(0, 3, 1, 2)


def _onednn_fusion_available(dtype: torch.dtype = torch.float32) -> bool:
    """Whether oneDNN's fused convolution + LeakyReLU runs in ``dtype`` here: in bfloat16 it needs
    AVX-512 (or AVX-NE-CONVERT) and refuses AVX2-only CPUs, where plain convolutions still take bf16."""
    if not (torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_convolution_pointwise")):
        return False
    if dtype == torch.bfloat16:
        try:
            return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
        except (AttributeError, RuntimeError):
            return False
    return True


class ConvLeaky(nn.Module):
    """3x3 'same' convolution with bias (BatchNorm folded in), then LeakyReLU.

    The dilation is given per call, because a layer running on polyphase sub-images
    uses a smaller one (see :class:`FusedBackbone`).
    """

    def __init__(self, weight: Tensor, bias: Tensor, dilation: int, slope: float, fuse: bool):
        super().__init__()
        self.register_buffer("weight", weight.contiguous(memory_format=torch.channels_last))
        self.register_buffer("bias", bias)
        self.dilation = dilation
        self.slope = slope
        self.fuse = fuse

    def forward(self, x: Tensor, dilation: int) -> Tensor:
        if self.fuse and x.device.type == "cpu":
            # oneDNN convolution with the LeakyReLU as a post-op (the kernel inductor uses).
            return torch.ops.mkldnn._convolution_pointwise(
                x,
                self.weight,
                self.bias,
                [dilation, dilation],
                [1, 1],
                [dilation, dilation],
                1,
                "leaky_relu",
                [self.slope],
                "",
            )
        y = F.conv2d(x, self.weight, self.bias, padding=dilation, dilation=dilation)
        return F.leaky_relu(y, self.slope, inplace=True)


class FusedBackbone(nn.Module):
    """A :class:`~kpn_core.model.DilatedBackbone` with BatchNorm folded, in ``dtype``.

    Args:
        backbone: the trained stack (conv, BatchNorm, LeakyReLU) x L, in eval mode.
        dtype: weight and activation dtype.
        tile: polyphase factor for layers whose dilation it divides (<= 1: never tile).
        fuse: run conv + LeakyReLU as one oneDNN primitive on CPU.
    """

    def __init__(self, backbone: DilatedBackbone, dtype: torch.dtype, tile: int, fuse: bool):
        super().__init__()
        mods = list(backbone)
        layers = []
        for conv, bn, act in zip(mods[0::3], mods[1::3], mods[2::3], strict=True):
            w, b = fold_batchnorm(conv, bn)
            layers.append(ConvLeaky(w.to(dtype), b.to(dtype), conv.dilation[0], act.negative_slope, fuse))
        self.layers = nn.ModuleList(layers)
        self.tile = tile
        self.stride = backbone.stride

    def forward(self, x: Tensor) -> Tensor:
        """(B, C_in, H, W) -> (B, C, H/s, W/s), channels_last (s: the stride, :func:`~kpn_core.model.to_backbone`)."""
        if self.stride > 1:
            x = to_backbone(x, self.stride).contiguous(memory_format=torch.channels_last)
        k = self.tile
        can_tile = k > 1 and x.shape[-2] % k == 0 and x.shape[-1] % k == 0
        tiled = False
        for layer in self.layers:
            want = can_tile and layer.dilation % k == 0
            if want != tiled:
                x = space_to_batch(x, k) if want else batch_to_space(x, k)
                tiled = want
            x = layer(x, layer.dilation // k if tiled else layer.dilation)
        return batch_to_space(x, k) if tiled else x


class FusedOrientationNet(nn.Module):
    """The O-Net's inference graph: (B, 3, H, W) in ``dtype`` -> front/back uv (B, 2, 2) float32."""

    def __init__(self, onet: OrientationNet, dtype: torch.dtype, tile: int, fuse: bool):
        super().__init__()
        self.stride = onet.stride
        self.backbone = FusedBackbone(onet.backbone, dtype, tile, fuse)
        self.head = nn.Conv2d(onet.head.in_channels, 2, 3, padding=1).to(dtype)
        self.head.load_state_dict(onet.head.state_dict())
        self.head.to(memory_format=torch.channels_last)

    def forward(self, x: Tensor) -> Tensor:
        logits = self.head(self.backbone(x)).float()
        return expected_uv(spatial_softmax(to_input_size(logits, self.stride)))


class FusedFlagClassifier(nn.Module):
    """A classifier O-Net's inference graph (:class:`kpn_core.model.FlagClassifier`, BatchNorm in eval
    mode): (B, 3, H, W) in ``dtype`` -> its front/back points (B, 2, 2) float32."""

    def __init__(self, onet: FlagClassifier, dtype: torch.dtype):
        super().__init__()
        self.net = copy.deepcopy(onet).eval().to(dtype).to(memory_format=torch.channels_last)

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)["uv"].float()


def fused_onet(onet: nn.Module, dtype: torch.dtype, tile: int, fuse: bool) -> nn.Module:
    """The inference graph of either kind of O-Net: (B, 3, H, W) -> front/back points (B, 2, 2) float32."""
    if isinstance(onet, FlagClassifier):
        return FusedFlagClassifier(onet, dtype)
    return FusedOrientationNet(onet, dtype, tile, fuse)


class FusedKeypointMaps(nn.Module):
    """The keypoint network's inference graph up to its maps.

    (B, 4, H, W) image + flag plane in ``dtype`` -> (B, 2N, H, W) float32: channels
    [0, N) are logits, [N, 2N) depths (without the depth offset).
    """

    def __init__(self, model: KeypointNet, dtype: torch.dtype, tile: int, fuse: bool):
        super().__init__()
        cfg = model.cfg
        self.stride = cfg.stride
        self.backbone = FusedBackbone(model.backbone, dtype, tile, fuse)
        heads = nn.Conv2d(cfg.channels, 2 * cfg.num_keypoints, 3, padding=1)
        with torch.no_grad():  # one convolution for both heads
            heads.weight.copy_(torch.cat([model.logit_head.weight, model.depth_head.weight]))
            heads.bias.copy_(torch.cat([model.logit_head.bias, model.depth_head.bias]))
        self.heads = heads.to(dtype).to(memory_format=torch.channels_last)

    def forward(self, x: Tensor) -> Tensor:
        maps = self.heads(self.backbone(x)).float()
        return to_input_size(maps, self.stride)


def map_spread_px(prob: Tensor) -> Tensor:
    """sqrt(E_p |x - E_p x|^2) of each map: (B, N, H, W) probabilities -> (B, N) pixels."""
    H, W = prob.shape[-2:]
    grid = pixel_grid(H, W, dtype=prob.dtype, device=prob.device)  # (H, W, 2)
    mean = torch.einsum("bnhw,hwc->bnc", prob, grid)
    second = torch.einsum("bnhw,hw->bn", prob, (grid * grid).sum(-1))
    return (second - (mean * mean).sum(-1)).clamp_min(0).sqrt()


def keypoint_sensitivity_px(prob: Tensor, logits: Tensor, shift_coef: float) -> Tensor:
    """Estimated keypoint shift caused by the low-precision path's logit errors.

    A logit perturbation delta moves the expectation by Cov_p(x, delta) to first order,
    and by Cauchy-Schwarz |Cov_p(x, delta)| <= spread_p * std_p(delta), where spread_p is
    :func:`map_spread_px`. Low-precision errors grow with the activations, so std_p(delta)
    scales with the logit map's standard deviation over pixels; the estimate is
    ``shift_coef * spread_p * std_pixels(logits)``, with ``shift_coef`` measured for the
    model (:func:`shift_coefficients`) because the bound itself is loose by 4x to 10x on
    broad maps. Peaky unimodal maps give tiny estimates; maps with several distant,
    nearly equal modes give large ones, and there any perturbation (low precision, or
    one grey level of sensor noise) moves the keypoint by pixels.

    Args:
        prob: (B, N, H, W) spatial softmax of ``logits``, float32.
        logits: (B, N, H, W) float32.
        shift_coef: the model's shift coefficient.
    Returns:
        (B, N) estimates in pixels.
    """
    return shift_coef * map_spread_px(prob) * logits.flatten(2).std(dim=-1)


def shift_coefficients(maps_low: Tensor, maps_ref: Tensor, num_keypoints: int, min_spread_px: float = 0.5) -> Tensor:
    """Measured keypoint shift / (spread_p * std_pixels(logits)) per map.

    Args:
        maps_low, maps_ref: (B, 2N, H, W) float32 maps of the low-precision and the
            float32 graph for the same inputs.
        min_spread_px: maps narrower than this are left out (their shift is rounding noise).
    Returns:
        (M,) coefficients of the M maps whose low-precision spread is at least ``min_spread_px``.
    """
    low, ref = maps_low[:, :num_keypoints], maps_ref[:, :num_keypoints]
    p_low, p_ref = spatial_softmax(low), spatial_softmax(ref)
    shift = (expected_uv(p_low) - expected_uv(p_ref)).abs().amax(dim=-1)  # (B, N)
    scale = map_spread_px(p_low) * low.flatten(2).std(dim=-1)
    keep = map_spread_px(p_low) >= min_spread_px
    return shift[keep] / scale[keep]


class FastKeypointNet(nn.Module):
    """Inference-only KeypointNet: same outputs as ``KeypointNet.forward`` in eval mode.

    With a low-precision ``dtype`` two guards keep the outputs those of float32 where
    low precision could change them (both off when ``dtype`` is float32):

    * the orientation flag is recomputed in float32 for samples whose O-Net margin
      |u_front - u_back| is below ``flag_margin_px``;
    * a sample is recomputed in float32 when any keypoint's estimated shift
      (:func:`keypoint_sensitivity_px`) exceeds ``guard_px``.

    Args:
        model: the trained network (read, not modified; its mode does not matter:
            BatchNorm's running statistics are folded in).
        dtype: convolution dtype (float32 or bfloat16).
        tile: polyphase factor for the large dilations (see module docstring).
        fuse: fuse conv + LeakyReLU with oneDNN on CPU (ignored elsewhere).
        flag_margin_px: O-Net margin below which the flag is recomputed (0: never).
        guard_px: sensitivity above which a sample is recomputed (0: never).
        shift_coef: the guard's coefficient (:func:`keypoint_sensitivity_px`). None:
            measured now on ``calibration_images`` (:meth:`calibrate_shift_coef`),
            times ``SHIFT_COEF_SAFETY``, at least ``MIN_SHIFT_COEF``.
        calibration_images: (B, 3, H, W) in [0, 1]; default: :func:`sample_photos` of
            ``CALIBRATION_PHOTOS`` at the model's image size.
        device: where the graph lives (and calibrates: bf16 kernels differ by device).
    """

    def __init__(
        self,
        model: KeypointNet,
        dtype: torch.dtype = torch.float32,
        tile: int = DEFAULT_TILE,
        fuse: bool = True,
        flag_margin_px: float = DEFAULT_FLAG_MARGIN_PX,
        guard_px: float = DEFAULT_GUARD_PX,
        shift_coef: float | None = None,
        calibration_images: Tensor | None = None,
        device: str | torch.device = "cpu",
        onet_mirror: bool = False,
    ):
        super().__init__()
        if onet_mirror and model.onet is None:
            raise ValueError("onet_mirror needs a model with an O-Net")
        self.onet_mirror = onet_mirror
        fuse32 = fuse and _onednn_fusion_available(torch.float32)
        fuse = fuse and _onednn_fusion_available(dtype)
        low = dtype != torch.float32
        self.dtype = dtype
        self.num_keypoints = model.cfg.num_keypoints
        self.depth_offset = model.cfg.depth_offset
        self.maps = FusedKeypointMaps(model, dtype, tile, fuse)
        self.maps_check = FusedKeypointMaps(model, torch.float32, tile, fuse32) if low and guard_px > 0 else None
        self.onet = fused_onet(model.onet, dtype, tile, fuse) if model.onet is not None else None
        check = model.onet is not None and low and flag_margin_px > 0
        self.onet_check = fused_onet(model.onet, torch.float32, tile, fuse32) if check else None
        self.flag_margin_px = flag_margin_px
        self.guard_px = guard_px
        self.last_rechecks = {"flag": 0, "keypoints": 0}  # per call, for benchmarks and logs
        self.to(device).eval()
        if self.maps_check is not None and shift_coef is None:
            if calibration_images is None:
                calibration_images = sample_photos(model.cfg.image_size, CALIBRATION_PHOTOS)
            calibration_images = calibration_images.to(device)
            shift_coef = max(MIN_SHIFT_COEF, SHIFT_COEF_SAFETY * self.calibrate_shift_coef(calibration_images))
            logger.debug("bf16 keypoint guard: shift coefficient %.4g (with margin)", shift_coef)
        self.shift_coef = shift_coef or 0.0

    @torch.inference_mode()
    def calibrate_shift_coef(self, images: Tensor) -> float:
        """Median :func:`shift_coefficients` of this graph against float32 on ``images`` (B, 3, H, W).

        Returns 0 when every calibration map is narrower than half a pixel.
        """
        images = images.float()
        B, _, H, W = images.shape
        flag = self.orientation_flag(images.to(self.dtype).contiguous(memory_format=torch.channels_last), images)
        x = torch.cat([images, flag.view(B, 1, 1, 1).expand(B, 1, H, W)], dim=1).contiguous(
            memory_format=torch.channels_last
        )
        coef = shift_coefficients(self.maps(x.to(self.dtype)), self.maps_check(x), self.num_keypoints)
        return float(coef.median()) if coef.numel() else 0.0

    def orientation_flag(self, x: Tensor, images: Tensor) -> Tensor:
        """(B,) float 0/1 flags from the O-Net (see :meth:`orientation`)."""
        return self.orientation(x, images)[0]

    def orientation(self, x: Tensor, images: Tensor) -> tuple[Tensor, Tensor]:
        """Flags and front/back pixels from the O-Net.

        Args:
            x: (B, 3, H, W) images in ``self.dtype``, channels_last.
            images: the same images in float32 (for the float32 recheck).
        Returns:
            ``flag`` (B,) float 0/1 and ``onet_uv`` (B, 2, 2) float32 (zeros without an O-Net).
        """
        if self.onet is None:  # as KeypointNet.forward without an O-Net: constant flag channel
            return torch.zeros(x.shape[0], device=x.device), torch.zeros(x.shape[0], 2, 2, device=x.device)
        uv = self._onet_uv(self.onet, x)
        if self.onet_check is not None:
            margin = uv[:, 0, 0] - uv[:, 1, 0]
            idx = (margin.abs() < self.flag_margin_px).nonzero().squeeze(1)
            self.last_rechecks["flag"] = len(idx)  # a device sync, but the flag decides everything downstream
            if len(idx):
                check = self._onet_uv(self.onet_check, images[idx].contiguous(memory_format=torch.channels_last))
                uv = uv.index_put((idx,), check)
        return flag_from_onet_uv(uv), uv

    def _onet_uv(self, onet: nn.Module, x: Tensor) -> Tensor:
        """(B, 2, 2) front/back pixels of ``onet``, mirror-averaged with ``onet_mirror``."""
        if not self.onet_mirror:
            return onet(x)
        return mirror_averaged_onet_uv(lambda im: onet(im.contiguous(memory_format=torch.channels_last)), x)

    def forward(self, images: Tensor) -> dict[str, Tensor]:
        """
        Args:
            images: (B, 3, H, W) float32 RGB in [0, 1].
        Returns:
            ``uv`` (B, N, 2) pixels, ``z`` (B, N) camera depth, ``flag`` (B,), ``spread`` (B, N)
            map spreads in pixels (:func:`map_spread_px`) and ``onet_uv`` (B, 2, 2) (zeros
            without an O-Net), float32.
        """
        B, _, H, W = images.shape
        N = self.num_keypoints
        x = images.to(self.dtype).contiguous(memory_format=torch.channels_last)
        flag, onet_uv = self.orientation(x, images)
        plane = flag.view(B, 1, 1, 1).expand(B, 1, H, W)
        x = torch.cat([images, plane], dim=1).contiguous(memory_format=torch.channels_last)
        maps = self.maps(x.to(self.dtype))  # (B, 2N, H, W) float32
        prob = spatial_softmax(maps[:, :N])
        if self.maps_check is not None:
            bound = keypoint_sensitivity_px(prob, maps[:, :N], self.shift_coef).amax(dim=1)  # (B,)
            idx = (bound > self.guard_px).nonzero().squeeze(1)
            self.last_rechecks["keypoints"] = len(idx)
            if len(idx):
                maps = maps.index_put((idx,), self.maps_check(x[idx]))
                prob = prob.index_put((idx,), spatial_softmax(maps[idx, :N]))
        z = (prob * (maps[:, N:] + self.depth_offset)).sum(dim=(-2, -1))
        return {"uv": expected_uv(prob), "z": z, "flag": flag, "spread": map_spread_px(prob), "onet_uv": onet_uv}
