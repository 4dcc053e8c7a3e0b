"""Configuration dataclasses: the one place where defaults, help texts and choices live.

Every checkpoint stores the resolved :class:`ModelConfig` (and the training run's
:class:`TrainConfig`) as JSON, so a model file is self-describing. ``kpn train``
generates one flag per field from these classes (kpn_core.cli.train): the default,
the help text and the choices of a flag are the field's. :func:`from_dict` rebuilds
a config from JSON and checks every value against the field's type.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Any

from .augment import AugmentConfig

# Camera used for renders, and the distance SfM scenes are scaled to. A 20-degree
# horizontal field of view at distance 7 frames an object whose longest side is 2
# (the canonical frame) with a margin, like a detector crop of a real camera frame.
DEFAULT_CAMERA_DISTANCE = 7.0
DEFAULT_FOV_DEG = 20.0

PAPER_DILATIONS = (1, 1, 2, 4, 8, 16, 1, 2, 4, 8, 16, 1)
SMALL_DILATIONS = (1, 2, 4, 8, 1, 2, 4, 8)


ONET_MODES = ("joint", "pretrained", "none")
ONET_KINDS = ("points", "classifier")
TRAIN_PRECISIONS = ("auto", "fp32", "bf16")  # autocast of a run (inference has kpn_core.fast.PRECISIONS)
TRAINABLE = ("all", "heads", "bn")  # what fine-tuning trains (kpn_core.train_step.apply_trainable)
LR_SCHEDULES = ("constant", "cosine")  # TrainConfig.lr_schedule (kpn_core.train_step.learning_rate)


def opt(default: Any, help: str, choices: tuple | None = None) -> Any:
    """A config field: its default, its help text and its allowed values (``kpn train --help`` shows them)."""
    return field(default=default, metadata={"help": help, "choices": choices})


@dataclass
class ModelConfig:
    """Network shape. ``paper()`` is the paper's network; ``small()`` trains on a CPU."""

    image_size: int = opt(128, "network input size in pixels (square)")
    num_keypoints: int = opt(10, "number of keypoints N")
    channels: int = opt(64, "backbone width")
    dilations: tuple[int, ...] = opt(PAPER_DILATIONS, "comma-separated dilation per backbone layer")
    stride: int = opt(
        1,
        "input pixels per backbone pixel: 1 is the paper's full-resolution network; s > 1 folds each s x s "
        "block into channels (pixel unshuffle), runs the backbone at 1/s of the size (s*s times fewer operations; "
        "a training step 3.1x faster at s = 2 on a CPU) and upsamples the head maps bilinearly to the input "
        "before the spatial softmax",
    )
    onet_channels: int = opt(32, "O-Net backbone width (the same backbone at half width)")
    onet_kind: str = opt(
        "points",
        "O-Net: points (the paper's: where the front and back points project, on the keypoint network's "
        "backbone at --onet-channels; the flag is their u order) or classifier (a stride-2 convolution pyramid "
        "of --onet-widths that scores the flag itself, antisymmetric under left-right mirroring; docs/results.md)",
        choices=ONET_KINDS,
    )
    onet_widths: tuple[int, ...] = opt((24, 48, 64, 96), "classifier O-Net: comma-separated width per stride-2 stage")
    use_onet: bool = opt(True, "whether the network has an O-Net (derived from onet_mode in training runs)")
    depth_offset: float = opt(
        DEFAULT_CAMERA_DISTANCE, "constant added to the depth maps (camera distance, object units; paper: 30)"
    )
    bn_momentum: float = opt(0.001, "batch-norm momentum (PyTorch convention: 1 - TF decay 0.999)")
    bn_eps: float = opt(1e-3, "batch-norm epsilon")
    leaky_slope: float = opt(0.1, "LeakyReLU slope")

    @classmethod
    def paper(cls, **kw: Any) -> ModelConfig:
        return cls(**kw)

    @classmethod
    def small(cls, **kw: Any) -> ModelConfig:
        # BN momentum 0.01 (statistics over ~100 steps): a short CPU run's running
        # statistics would otherwise still sit near their initial values.
        base = dict(image_size=64, channels=32, onet_channels=16, dilations=SMALL_DILATIONS, bn_momentum=0.01)
        base.update(kw)
        return cls(**base)


@dataclass
class LossConfig:
    """Loss weights and constants; defaults are the reference implementation's."""

    pose: float = opt(0.2, "weight of the relative-pose loss")
    consistency: float = opt(1.0, "weight of the multi-view consistency loss")
    rigidity: float = opt(
        0.0,
        "weight of the 3D consistency loss: the shape of view a's keypoints turned by the true rotation against "
        "view b's, each set centred and scaled to unit RMS (not in the paper; 0 = off)",
    )
    separation: float = opt(1.0, "weight of the separation loss")
    silhouette: float = opt(1.0, "weight of the silhouette loss")
    orientation: float = opt(1.0, "weight of the O-Net loss")
    flag: float = opt(
        0.0,
        "weight, inside the O-Net loss, of a logistic loss on the sign of its margin u_front - u_back "
        "(0 = the paper's L2 on the points alone; trains the flag where front and back project close)",
    )
    flag_softness_px: float = opt(2.0, "margin scale of the flag loss, pixels")
    variance: float = opt(0.5, "weight of the variance loss")
    separation_delta: float = opt(0.05, "separation threshold on the squared 3D distance (object units)")
    pose_noise: float = opt(0.1, "std of the Gaussian noise on both keypoint sets before Procrustes (object units)")
    pose_draws: int = opt(
        1, "pose-noise draws averaged per step (1 = the paper; more cuts the noise variance of the pose gradient)"
    )
    landmarks: float = opt(1.0, "weight of the supervised baseline's L2 loss to the landmarks")


@dataclass
class TrainConfig:
    """One training run. Saved with every checkpoint of the run."""

    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    steps: int = opt(200_000, "optimisation steps")
    batch_size: int = opt(8, "pairs per step and process (the paper: 8 x 32 replicas)")
    accumulate: int = opt(1, "micro-batches of --batch pairs per step (gradient accumulation: effective batch x this)")
    lr: float = opt(1e-3, "Adam learning rate (the whole run with --lr-schedule constant; the start with cosine)")
    lr_schedule: str = opt(
        "constant",
        "constant (the paper's) or cosine: after --lr-decay-start steps the rate falls along half a cosine to "
        "--lr-min-ratio x --lr at the last step",
        LR_SCHEDULES,
    )
    lr_decay_start: int = opt(
        0, "cosine schedule: steps at the full rate before it starts to fall (--steps or more: never)"
    )
    lr_min_ratio: float = opt(0.05, "cosine schedule: the last step's rate as a fraction of --lr")
    grad_clip: float = opt(5.0, "clip the global gradient norm to this")
    onet_mode: str = opt(
        "joint",
        "orientation network: joint (trained alongside), pretrained (frozen, from --onet-checkpoint) or none",
        choices=ONET_MODES,
    )
    onet_checkpoint: str | None = opt(None, "model file whose O-Net is loaded and frozen (--onet-mode pretrained)")
    init_checkpoint: str | None = opt(
        None, "model file whose weights the run starts from: the same network (fine-tuning), or one at 1/f of "
        "the input size whose --dilations times f are this run's (a 64 px run from a 32 px model)"
    )
    flag_switch_fraction: float = opt(
        0.225, "joint O-Net: fraction of steps fed the true orientation flag (paper: 45k of 200k)"
    )
    flag_switch_accuracy: float | None = opt(
        None,
        "joint O-Net: after that fraction, keep the true flag until the O-Net's running training accuracy reaches "
        "this (unset: switch at the fraction)",
    )
    onet_only: bool = opt(False, "train the orientation network alone (for a later --onet-mode pretrained run)")
    supervised: bool = opt(False, "baseline: L2 loss to the dataset's landmarks instead of the unsupervised losses")
    seed: int = opt(0, "seed of the weights, data order and pose noise")
    precision: str = opt("auto", "autocast precision; auto = bf16 where the hardware has it", TRAIN_PRECISIONS)
    channels_last: bool = opt(True, "NHWC memory layout for the convolutions (faster with bf16 on AMX and GPUs)")
    num_workers: int = opt(2, "data loading processes")
    log_every: int = opt(50, "steps between log.csv rows")
    checkpoint_every: int = opt(1000, "steps between checkpoints")
    val_every: int = opt(1000, "steps between validations (with --val)")
    val_pairs: int = opt(256, "held-out pairs evaluated per validation")
    trainable: str = opt(
        "all",
        "fine-tuning: all, heads (keypoint and depth heads; the backbone and its BN statistics frozen) or bn "
        "(BN layers only)",
        TRAINABLE,
    )
    # what is done to training views when they are loaded: a new photo behind the object, camera effects
    augment: AugmentConfig = field(default_factory=AugmentConfig.none, metadata={"help": "training-view augmentation"})


def to_dict(cfg: Any) -> dict:
    """A JSON-ready dict of a (nested) config dataclass."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def from_dict(cls: type, data: Any, where: str = "") -> Any:
    """Build a (nested) config dataclass from JSON data, checking every value's type.

    JSON numbers and lists are accepted where the field wants a float or a tuple; anything
    else of the wrong type, and unknown keys, raise ValueError naming the field, e.g.
    ``model.num_keypoints must be an integer, got '10'``.
    """
    if not isinstance(data, dict):
        name = where.rstrip(".") or cls.__name__
        raise ValueError(f"{name} must be a JSON object of {cls.__name__} fields, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} field {where}{unknown[0]!r} (fields: {', '.join(sorted(names))})")
    return cls(**{k: _typed(v, hints[k], f"{where}{k}") for k, v in data.items()})


# How errors name the types (the words of check_train_numbers).
_KIND = {int: "integer", float: "number", str: "string", bool: "boolean"}
_KIND_A = {int: "an integer", float: "a number", str: "a string", bool: "true or false"}


def _typed(value: Any, tp: Any, name: str) -> Any:
    """``value`` as the annotated type ``tp`` (see :func:`from_dict`)."""
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, f"{name}.")
    if isinstance(tp, types.UnionType):  # X | None
        options = typing.get_args(tp)
        if value is None and type(None) in options:
            return None
        tp = next(t for t in options if t is not type(None))
    origin = typing.get_origin(tp)
    if origin is tuple:  # tuple[int, ...]
        item = typing.get_args(tp)[0]
        if isinstance(value, (list, tuple)) and all(_is(v, item) for v in value):
            return tuple(item(v) for v in value)
        raise ValueError(f"{name} must be a list of {_KIND[item]}s, got {value!r}")
    if _is(value, tp):
        return tp(value)
    raise ValueError(f"{name} must be {_KIND_A[tp]}, got {value!r}")


def _is(value: Any, tp: type) -> bool:
    """JSON-compatible type check: bools are not numbers, ints are floats."""
    if tp is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, tp)


# ----------------------------------------------------------------------------- training runs


PRESETS = ("paper", "small", "strided")  # names of preset()


def preset(name: str) -> TrainConfig:
    """Named starting points: ``paper`` (the authors' setup), ``small`` (a CPU run) and ``strided``.

    ``small`` is the small network at 64 px with batch 8 and 3000 steps. Its batch
    norm averages over about 100 steps (momentum 0.01) instead of the paper's 1000:
    a short run would otherwise evaluate with running statistics that have not yet
    moved from their initial values. It keeps the paper's loss weights and averages
    the pose loss over 128 noise draws, which is what makes them learn at batch 8
    (docs/results.md); in joint O-Net mode the keypoint net is fed the true flag for
    30% of the steps and then until the O-Net is right 95% of the time.

    ``strided`` is ``small`` with the backbone at half the input size (``stride=2``: 2 x 2
    pixel blocks folded into channels, head maps upsampled back): about 3x cheaper per
    training step on a CPU (benchmarks/strided.py), and a 32 px ``small`` model starts it
    exactly (kpn_core.checkpoint.stride_scale).
    """
    if name == "paper":
        return TrainConfig()
    if name in ("small", "strided"):
        return TrainConfig(
            model=ModelConfig.small(bn_momentum=0.01, stride=2 if name == "strided" else 1),
            loss=LossConfig(pose_draws=128),
            steps=3000,
            batch_size=8,
            log_every=25,
            checkpoint_every=250,
            val_every=250,
            val_pairs=128,
            flag_switch_fraction=0.3,
            flag_switch_accuracy=0.95,
        )
    raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")


def validate_config(cfg: TrainConfig) -> None:
    """Raise ValueError naming the first inconsistent setting."""
    check_train_numbers(cfg)  # finite numbers, sizes bounded before anything is allocated
    for section, obj in (("", cfg), ("model.", cfg.model), ("loss.", cfg.loss)):
        for f in dataclasses.fields(obj):
            choices = f.metadata.get("choices")
            if choices is not None and getattr(obj, f.name) not in choices:
                raise ValueError(f"{section}{f.name} must be one of {list(choices)}, got {getattr(obj, f.name)!r}")
    if cfg.onet_mode == "pretrained" and not cfg.onet_checkpoint:
        raise ValueError("onet_mode 'pretrained' needs onet_checkpoint (a model file whose O-Net is loaded and frozen)")
    for name in ("steps", "batch_size", "accumulate", "log_every", "checkpoint_every", "val_every", "val_pairs"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name} must be at least 1, got {getattr(cfg, name)}")
    if not (cfg.lr > 0 and cfg.grad_clip > 0):
        raise ValueError(f"lr and grad_clip must be positive, got lr={cfg.lr}, grad_clip={cfg.grad_clip}")
    if cfg.lr_decay_start < 0:
        raise ValueError(f"lr_decay_start must be >= 0, got {cfg.lr_decay_start}")
    if not 0.0 < cfg.lr_min_ratio <= 1.0:
        raise ValueError(f"lr_min_ratio must be in (0, 1], got {cfg.lr_min_ratio}")
    if not 0.0 <= cfg.flag_switch_fraction <= 1.0:
        raise ValueError(f"flag_switch_fraction must be in [0, 1], got {cfg.flag_switch_fraction}")
    if cfg.num_workers < 0:
        raise ValueError(f"num_workers must be >= 0, got {cfg.num_workers}")
    if cfg.trainable not in ("all", "heads", "bn"):
        raise ValueError(f"trainable must be all, heads or bn, got {cfg.trainable!r}")
    if cfg.onet_only and (cfg.onet_mode != "joint" or cfg.supervised):
        raise ValueError("onet_only trains the O-Net alone: it needs onet_mode 'joint' and not supervised")
    if cfg.flag_switch_accuracy is not None and not 0.5 <= cfg.flag_switch_accuracy <= 1.0:
        raise ValueError(f"flag_switch_accuracy must be in [0.5, 1] (or unset), got {cfg.flag_switch_accuracy}")
    cfg.augment.validate()
    if cfg.loss.pose_draws < 1:
        raise ValueError(f"loss.pose_draws must be at least 1, got {cfg.loss.pose_draws}")
    if not cfg.supervised and cfg.model.num_keypoints < 3:
        raise ValueError(f"the pose loss needs at least 3 keypoints, got num_keypoints={cfg.model.num_keypoints}")


def model_config_for(cfg: TrainConfig) -> ModelConfig:
    """The network of a run: the O-Net exists unless ``onet_mode`` is ``none``."""
    return dataclasses.replace(cfg.model, use_onet=cfg.onet_mode != "none")


# ----------------------------------------------------------------------------- validation

MAX_IMAGE_SIZE = 1024  # network input side; beyond it one batch of feature maps alone needs tens of GB
MAX_CHANNELS = 1024


def _number(value: Any, name: str, *, integer: bool = False) -> float:
    kinds = (int,) if integer else (int, float)
    if isinstance(value, bool) or not isinstance(value, kinds):
        raise ValueError(f"{name} must be {'an integer' if integer else 'a number'}, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return value


def _ints_in(values: Any, lo: int, hi: int) -> bool:
    """Whether ``values`` is a non-empty tuple or list of integers (not booleans) in [lo, hi]."""
    return (
        isinstance(values, (tuple, list))
        and bool(values)
        and all(isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi for v in values)
    )


def check_model_config(cfg: ModelConfig, prefix: str = "") -> None:
    """Raise ValueError naming the first field of a ModelConfig outside its range.

    Sizes are bounded before anything is allocated: a typo such as ``--size 100000``
    is refused here instead of trying to allocate tens of gigabytes.
    """
    p = prefix
    size = _number(cfg.image_size, f"{p}image_size", integer=True)
    if not 16 <= size <= MAX_IMAGE_SIZE:
        raise ValueError(f"{p}image_size must be in [16, {MAX_IMAGE_SIZE}] pixels, got {size}")
    if not 1 <= _number(cfg.num_keypoints, f"{p}num_keypoints", integer=True) <= 1024:
        raise ValueError(f"{p}num_keypoints must be in [1, 1024], got {cfg.num_keypoints}")
    for name in ("channels", "onet_channels"):
        v = _number(getattr(cfg, name), p + name, integer=True)
        if not 1 <= v <= MAX_CHANNELS:
            raise ValueError(f"{p}{name} must be in [1, {MAX_CHANNELS}], got {v}")
    if cfg.onet_kind not in ONET_KINDS:
        raise ValueError(f"{p}onet_kind must be one of {', '.join(ONET_KINDS)}, got {cfg.onet_kind!r}")
    w = cfg.onet_widths
    if not _ints_in(w, 1, MAX_CHANNELS) or len(w) > 8:
        raise ValueError(f"{p}onet_widths must be 1 to 8 integers in [1, {MAX_CHANNELS}], got {w!r}")
    dil = cfg.dilations
    if not _ints_in(dil, 1, size):
        raise ValueError(f"{p}dilations must be a non-empty list of integers in [1, image_size], got {dil!r}")
    stride = _number(cfg.stride, f"{p}stride", integer=True)
    if not 1 <= stride <= 8 or size % stride:
        raise ValueError(f"{p}stride must be in [1, 8] and divide image_size {size}, got {stride}")
    if not isinstance(cfg.use_onet, bool):
        raise ValueError(f"{p}use_onet must be true or false, got {cfg.use_onet!r}")
    _number(cfg.depth_offset, f"{p}depth_offset")
    if not 0 <= _number(cfg.bn_momentum, f"{p}bn_momentum") <= 1:
        raise ValueError(f"{p}bn_momentum must be in [0, 1], got {cfg.bn_momentum}")
    if not _number(cfg.bn_eps, f"{p}bn_eps") > 0:
        raise ValueError(f"{p}bn_eps must be positive, got {cfg.bn_eps}")
    if not _number(cfg.leaky_slope, f"{p}leaky_slope") >= 0:
        raise ValueError(f"{p}leaky_slope must be non-negative, got {cfg.leaky_slope}")


def check_loss_config(cfg: LossConfig, prefix: str = "loss.") -> None:
    """Raise ValueError naming the first LossConfig field that is not finite and in range
    (weights >= 0; ``--noise nan`` would silently turn the noise off)."""
    for f in dataclasses.fields(cfg):
        v = _number(getattr(cfg, f.name), prefix + f.name)
        if f.name in ("separation_delta", "flag_softness_px") and not v > 0:
            raise ValueError(f"{prefix}{f.name} must be positive, got {v}")
        if v < 0:
            raise ValueError(f"{prefix}{f.name} must be non-negative, got {v}")


def check_train_numbers(cfg: TrainConfig) -> None:
    """Finite learning rate and clip, and the model and loss sections in range."""
    for name in ("lr", "grad_clip", "flag_switch_fraction", "lr_min_ratio"):
        _number(getattr(cfg, name), name)
    check_model_config(cfg.model, "model.")
    check_loss_config(cfg.loss, "loss.")
