"""Model files: safetensors weights with the full configuration in the header.

A model file loads without executing pickled code and needs nothing else:
``load_model(path)`` rebuilds the network from the ModelConfig stored inside it.
Writes are atomic (kpn_core.files.atomic_write), so a killed run never leaves a
truncated model that looks valid.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import os
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file
from torch import Tensor

from .confidence import INFO_KEY as CONFIDENCE_KEY
from .config import ModelConfig, check_model_config, from_dict, to_dict
from .files import atomic_write
from .model import KeypointNet

log = logging.getLogger(__name__)
# ModelConfig fields that shape only the O-Net.
ONET_FIELDS = frozenset({"onet_kind", "onet_widths", "onet_channels"})

MODEL_SUFFIX = ".safetensors"
#: The model kpn_core ships (package data, docs/models.md): what ``kpn predict``, ``kpn eval``,
#: ``kpn finetune``, the demo and the ROS node use when no model is named.
SHIPPED_MODEL = Path(__file__).resolve().parent / "models" / ("default" + MODEL_SUFFIX)


class CheckpointError(ValueError):
    """A model file is missing or unreadable; the message names it."""


def resolve_model_path(path: str | os.PathLike) -> Path:
    """Accept ``RUN/model``, ``RUN/model.safetensors`` or a run directory ``RUN``."""
    p = Path(path)
    for candidate in (p, p.with_name(p.name + MODEL_SUFFIX), p / ("model" + MODEL_SUFFIX)):
        if candidate.is_file():
            return candidate
    raise CheckpointError(f"{path}: no model file there (expected a {MODEL_SUFFIX} file or a run directory)")


def save_model(path: str | os.PathLike, model: KeypointNet, info: dict[str, Any] | None = None) -> Path:
    """Write a model file.

    Args:
        path: destination (``.safetensors`` is appended if missing).
        model: the network; its ``cfg`` is stored.
        info: extra JSON-able facts (training config, step, metrics).
    Returns:
        the path written.
    """
    path = Path(path)
    if path.suffix != MODEL_SUFFIX:
        path = path.with_name(path.name + MODEL_SUFFIX)
    model = getattr(model, "module", model)  # unwrap DistributedDataParallel
    tensors = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}
    header = {"kpn_model_config": json.dumps(to_dict(model.cfg)), "kpn_info": json.dumps(info or {})}
    atomic_write(path, lambda tmp: save_file(tensors, str(tmp), metadata=header))
    return path


def read_header(path: str | os.PathLike) -> tuple[ModelConfig, dict]:
    """The ModelConfig and info dict stored in a model file, without loading weights."""
    p = resolve_model_path(path)
    try:
        with safe_open(str(p), framework="pt") as f:
            meta = f.metadata() or {}
    except (SafetensorError, OSError) as e:
        raise CheckpointError(f"{p}: not a readable model file ({e})") from None
    if "kpn_model_config" not in meta:
        raise CheckpointError(f"{p}: safetensors file without a kpn model configuration")
    try:
        raw = json.loads(meta["kpn_model_config"])
        info = json.loads(meta.get("kpn_info", "{}"))
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{p}: the kpn header is not valid JSON ({e.msg})") from None
    if not isinstance(raw, dict) or not isinstance(info, dict):
        raise CheckpointError(f"{p}: the kpn header must hold JSON objects")
    try:
        cfg = from_dict(ModelConfig, raw)
        check_model_config(cfg)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{p}: model configuration in the header: {e}") from None
    return cfg, info


def load_model(path: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[KeypointNet, dict]:
    """Rebuild a network from a model file, in eval mode.

    Returns:
        (model, info) where info is the dict given to :func:`save_model`.
    """
    p = resolve_model_path(path)
    cfg, info = read_header(p)
    model = KeypointNet(cfg)
    try:
        state = load_file(str(p), device="cpu")
        model.load_state_dict(state)
    except (SafetensorError, RuntimeError, OSError) as e:
        raise CheckpointError(
            f"{p}: weights do not match the stored configuration ({str(e).splitlines()[0]})"
        ) from None
    for name, t in state.items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise CheckpointError(f"{p}: tensor {name!r} holds non-finite values (NaN or infinity); not a usable model")
    return model.to(device).eval(), info


def load_pretrained_onet(model: KeypointNet, path: str | os.PathLike) -> dict:
    """Copy the O-Net weights of a model file into ``model`` and freeze them.

    Returns:
        the file's info.
    Raises:
        ValueError: the file has no O-Net or one of another width/depth.
    """
    source, source_info = load_model(path)
    if source.onet is None or model.onet is None:
        raise ValueError(f"{path}: model file has no orientation network to load")
    theirs, ours = source.cfg, model.cfg
    if theirs.onet_kind != ours.onet_kind or (
        ours.onet_kind == "classifier" and tuple(theirs.onet_widths) != tuple(ours.onet_widths)
    ):
        raise ValueError(
            f"{path}: its O-Net ({theirs.onet_kind}, widths {list(theirs.onet_widths)}) is not this model's "
            f"({ours.onet_kind}, widths {list(ours.onet_widths)}): a run sets them with --onet-kind and --onet-widths"
        )
    if ours.onet_kind == "classifier":  # independent of the keypoint network's shape
        model.onet.load_state_dict(source.onet.state_dict())
        model.onet.requires_grad_(False)
        return source_info
    dilations = tuple(ours.dilations)
    if ours.onet_channels != theirs.onet_channels or ours.stride != theirs.stride or dilations not in (
        tuple(theirs.dilations),
        _dilated(theirs, _size_factor(theirs, ours)),  # the same filters for an f-times image (dilation_scale)
    ):
        raise ValueError(
            f"{path}: its O-Net (channels {theirs.onet_channels}, dilations {list(theirs.dilations)}, stride "
            f"{theirs.stride} at {theirs.image_size} px) does not match this model's (channels {ours.onet_channels}, "
            f"dilations {list(ours.dilations)}, stride {ours.stride} at {ours.image_size} px)"
        )
    model.onet.load_state_dict(source.onet.state_dict())  # same widths and depth, so the shapes match
    model.onet.requires_grad_(False)
    return source_info


def replace_onet(model: KeypointNet, info: dict[str, Any], path: str | os.PathLike) -> dict[str, Any]:
    """Put the O-Net of the model file ``path`` into ``model`` (checked as :func:`load_pretrained_onet`).

    For a model whose keypoint network and O-Net were trained in different runs (the O-Net of
    ``kpn train --onet-only``). The O-Net's flag chooses the keypoint network's orientation
    input at inference; the keypoint template (fitted with the true flag) stays valid.

    Returns:
        ``info`` recording the O-Net's file, step and validation figures under ``onet_from``,
        without the confidence model: that was fitted to the old O-Net's flag margins
        (``kpn calibrate`` fits it again).
    """
    source_info = load_pretrained_onet(model, path)
    onet_from = {"file": str(path), **{k: source_info[k] for k in ("step", "val") if k in source_info}}
    return {**{k: v for k, v in info.items() if k != CONFIDENCE_KEY}, "onet_from": onet_from}


def _size_factor(source: ModelConfig, target: ModelConfig) -> int:
    """f when ``target``'s input is f >= 2 times ``source``'s and ``source`` is a full-resolution
    network, else 0 (a strided source's folded blocks would not carry over exactly)."""
    f, rest = divmod(target.image_size, source.image_size)
    return f if f >= 2 and rest == 0 and source.stride == 1 else 0


def _dilated(cfg: ModelConfig, f: int) -> tuple[int, ...]:
    """``cfg``'s backbone dilations, f times each."""
    return tuple(d * f for d in cfg.dilations)


def dilation_scale(source: ModelConfig, target: ModelConfig) -> int | None:
    """The factor f >= 2 by which ``target`` is ``source`` at f times the input size, else None.

    That is: ``target.image_size == f * source.image_size``, every backbone dilation f times
    the source's, and every other field equal. Such a network runs the source's filters on an
    image f times larger: its backbone features at the pixels (f*i, f*j) of an image upsampled
    f times (nearest) are exactly the source's at (i, j) (tests/test_checkpoint.py), so the
    source's training carries over and only the 3x3 heads see a finer map.
    """
    f = _size_factor(source, target)
    scaled = dataclasses.replace(source, image_size=target.image_size, dilations=_dilated(source, f))
    return f if f and to_dict(scaled) == to_dict(target) else None


def stride_scale(source: ModelConfig, target: ModelConfig) -> int | None:
    """The factor f >= 2 by which ``target`` is ``source`` on f times the input, f times strided, else None.

    That is: ``source.stride == 1``, ``target.image_size == f * source.image_size``,
    ``target.stride == f`` and every other field equal (dilations included). Such a network is the source's on the
    f x f block means of its input when its first convolutions weigh every folded pixel of a
    block by 1/(f*f) (:func:`block_mean_stem`): the source's training carries over exactly
    up to the bilinear upsampling of the head maps (tests/test_checkpoint.py).
    """
    f = _size_factor(source, target)
    scaled = dataclasses.replace(source, image_size=target.image_size, stride=f)
    return f if f and to_dict(scaled) == to_dict(target) else None


def block_mean_stem(weight: Tensor, f: int) -> Tensor:
    """(C_out, C_in * f*f, k, k) first-layer weights that see the f x f block mean of each input channel.

    Args:
        weight: (C_out, C_in, k, k) the source's first convolution.
        f: block size; channel ``c*f*f + i`` of the folded input (:func:`kpn_core.model.to_backbone`)
            is pixel i of channel c's block.
    """
    return weight.repeat_interleave(f * f, dim=1) / (f * f)


_STEMS = ("backbone.0.weight", "onet.backbone.0.weight")  # the first convolutions, which see the folded input


def load_initial_weights(model: KeypointNet, path: str | os.PathLike) -> None:
    """Start from the weights of a model file (fine-tuning, or a smaller size's model).

    The file's network must have this run's shape, or be this run's at 1/f of the input size:
    with 1/f of its dilations (:func:`dilation_scale`; how a 64 px run starts from a 32 px model)
    or with 1/f of its stride (:func:`stride_scale`; a strided 64 px run from a 32 px model).

    Raises:
        ValueError: the file's network has another shape than this run's (the message names the
            fields, and the dilations that would take a smaller model's filters to this size).
    """
    source, _ = load_model(path)
    theirs, ours = to_dict(source.cfg), to_dict(model.cfg)
    diff = sorted(k for k in ours if theirs.get(k) != ours[k])
    if source.cfg.onet_kind != model.cfg.onet_kind and set(diff) <= ONET_FIELDS:
        # Another kind of O-Net on the same keypoint network: the keypoints start from the file, the O-Net afresh
        # (a classifier O-Net's --onet-only stage for a shipped model).
        keypoint_net = {k: v for k, v in source.state_dict().items() if not k.startswith("onet.")}
        model.load_state_dict({**model.state_dict(), **keypoint_net})
        log.info("%s: keypoint network loaded; its O-Net (%s) is not this run's (%s), which starts from random "
                 "weights", path, source.cfg.onet_kind, model.cfg.onet_kind)  # fmt: skip
        return
    f = stride_scale(source.cfg, model.cfg)
    if f:
        state = source.state_dict()
        model.load_state_dict({k: block_mean_stem(v, f) if k in _STEMS else v for k, v in state.items()})
        return
    if source.cfg != model.cfg and dilation_scale(source.cfg, model.cfg) is None:
        hint = ""
        dilations = _dilated(source.cfg, _size_factor(source.cfg, model.cfg))
        if dilation_scale(source.cfg, dataclasses.replace(model.cfg, dilations=dilations)):
            hint = (
                f" (to start a {model.cfg.image_size} px run from this {source.cfg.image_size} px model, dilate its "
                f"filters: --dilations {','.join(map(str, dilations))}, or keep them (--dilations "
                f"{','.join(map(str, source.cfg.dilations))}) and stride the input: --stride "
                f"{_size_factor(source.cfg, model.cfg)})"
            )
        raise ValueError(f"{path}: its network differs from this run's in {', '.join(diff)}{hint}")
    model.load_state_dict(source.state_dict())
