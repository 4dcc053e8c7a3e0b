"""Configuration dataclasses: the one place where defaults live.

Every checkpoint stores the resolved :class:`ModelConfig` (and the training run's
:class:`TrainConfig`) as JSON, so a model file is self-describing. CLIs build these
from flags; tests check that CLI defaults equal the dataclass defaults.
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any

# Camera used for renders, and the distance SfM scenes are scaled to. A 20-degree
# horizontal field of view at distance 7 frames an object whose longest side is 2
# (the canonical frame) with a margin, like a detector crop of a real camera frame.
DEFAULT_CAMERA_DISTANCE = 7.0
DEFAULT_FOV_DEG = 20.0

PAPER_DILATIONS = (1, 1, 2, 4, 8, 16, 1, 2, 4, 8, 16, 1)
SMALL_DILATIONS = (1, 2, 4, 8, 1, 2, 4, 8)


@dataclass
class ModelConfig:
    """Network shape. ``paper()`` is the paper's network; ``small()`` trains on a CPU."""

    image_size: int = 128
    num_keypoints: int = 10
    channels: int = 64
    dilations: tuple[int, ...] = PAPER_DILATIONS
    onet_channels: int = 32  # the orientation network is the same backbone at half width
    use_onet: bool = True
    depth_offset: float = DEFAULT_CAMERA_DISTANCE  # added to the depth maps (paper: camera distance 30)
    bn_momentum: float = 0.001  # PyTorch momentum = 1 - TF decay 0.999
    bn_eps: float = 1e-3
    leaky_slope: float = 0.1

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

    pose: float = 0.2
    consistency: float = 1.0
    separation: float = 1.0
    silhouette: float = 1.0
    orientation: float = 1.0
    variance: float = 0.5
    separation_delta: float = 0.05  # threshold on the squared 3D distance, object units (longest side 2)
    pose_noise: float = 0.1  # std of the Gaussian noise added to both keypoint sets before Procrustes
    landmarks: float = 1.0  # supervised baseline: weight of the L2 loss to ground-truth landmarks


@dataclass
class TrainConfig:
    """One training run. Saved with every checkpoint of the run."""

    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    steps: int = 200_000
    batch_size: int = 8  # per process; the paper used 8 x 32 replicas
    lr: float = 1e-3
    grad_clip: float = 5.0
    onet_mode: str = "joint"  # joint | pretrained | none
    onet_checkpoint: str | None = None  # for onet_mode = pretrained
    init_checkpoint: str | None = None  # start from these weights (fine-tuning); same network shape
    flag_switch_fraction: float = 0.225  # joint mode: feed the true flag until this fraction of steps (45k / 200k)
    supervised: bool = False  # baseline: L2 to ground-truth landmarks instead of the unsupervised losses
    seed: int = 0
    precision: str = "auto"  # auto | fp32 | bf16 (autocast; auto = bf16 where the hardware has it)
    channels_last: bool = True  # NHWC convolutions: faster with bf16 on CPUs with AMX and on GPUs
    num_workers: int = 2
    log_every: int = 50
    checkpoint_every: int = 1000
    val_every: int = 1000
    val_pairs: int = 256
    # fine-tuning: all | heads (keypoint and depth heads; backbone and its BN statistics frozen) | bn (BN layers only)
    trainable: str = "all"


def to_dict(cfg: Any) -> dict:
    """A JSON-ready dict of a (nested) config dataclass."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def from_dict(cls: type, data: dict) -> Any:
    """Build a (nested) config dataclass from a dict, rejecting unknown keys."""
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(names)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} keys: {sorted(unknown)}")
    kwargs = {}
    for key, value in data.items():
        sub = {"model": ModelConfig, "loss": LossConfig}.get(key) if cls is TrainConfig else None
        if sub is not None and isinstance(value, dict):
            value = from_dict(sub, value)
        elif key == "dilations":
            value = tuple(int(d) for d in value)
        kwargs[key] = value
    return cls(**kwargs)


# ----------------------------------------------------------------------------- training runs

ONET_MODES = ("joint", "pretrained", "none")
TRAIN_PRECISIONS = ("auto", "fp32", "bf16")  # autocast of a run (inference has kpn_core.fast.PRECISIONS)


def preset(name: str) -> TrainConfig:
    """Named starting points: ``paper`` (the authors' setup) and ``small`` (a CPU run).

    ``small`` is the small network at 64 px with batch 8 and 3000 steps. Its batch
    norm averages over about 100 steps (momentum 0.01) instead of the paper's 1000:
    a short run would otherwise evaluate with running statistics that have not yet
    moved from their initial values.
    """
    if name == "paper":
        return TrainConfig()
    if name == "small":
        return TrainConfig(
            model=ModelConfig.small(bn_momentum=0.01),
            steps=3000,
            batch_size=8,
            log_every=25,
            checkpoint_every=250,
            val_every=250,
            val_pairs=128,
            flag_switch_fraction=0.3,
        )
    raise ValueError(f"unknown preset {name!r}; choose 'paper' or 'small'")


def validate_config(cfg: TrainConfig) -> None:
    """Raise ValueError naming the first inconsistent setting."""
    check_train_numbers(cfg)  # finite numbers, sizes bounded before anything is allocated
    if cfg.onet_mode not in ONET_MODES:
        raise ValueError(f"onet_mode must be one of {list(ONET_MODES)}, got {cfg.onet_mode!r}")
    if cfg.onet_mode == "pretrained" and not cfg.onet_checkpoint:
        raise ValueError("onet_mode 'pretrained' needs onet_checkpoint (a model file whose O-Net is loaded and frozen)")
    if cfg.precision not in TRAIN_PRECISIONS:
        raise ValueError(f"precision must be one of {list(TRAIN_PRECISIONS)}, got {cfg.precision!r}")
    for name in ("steps", "batch_size", "log_every", "checkpoint_every", "val_every", "val_pairs"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name} must be at least 1, got {getattr(cfg, name)}")
    if not (cfg.lr > 0 and cfg.grad_clip > 0):
        raise ValueError(f"lr and grad_clip must be positive, got lr={cfg.lr}, grad_clip={cfg.grad_clip}")
    if not 0.0 <= cfg.flag_switch_fraction <= 1.0:
        raise ValueError(f"flag_switch_fraction must be in [0, 1], got {cfg.flag_switch_fraction}")
    if cfg.num_workers < 0:
        raise ValueError(f"num_workers must be >= 0, got {cfg.num_workers}")
    if cfg.trainable not in ("all", "heads", "bn"):
        raise ValueError(f"trainable must be all, heads or bn, got {cfg.trainable!r}")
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
    dil = cfg.dilations
    if not isinstance(dil, (tuple, list)) or not dil or not all(
        isinstance(d, int) and not isinstance(d, bool) and 1 <= d <= size for d in dil
    ):
        raise ValueError(f"{p}dilations must be a non-empty list of integers in [1, image_size], got {dil!r}")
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
        if f.name == "separation_delta" and not v > 0:
            raise ValueError(f"{prefix}{f.name} must be positive, got {v}")
        if v < 0:
            raise ValueError(f"{prefix}{f.name} must be non-negative, got {v}")


def check_train_numbers(cfg: TrainConfig) -> None:
    """Finite learning rate and clip, and the model and loss sections in range."""
    for name in ("lr", "grad_clip", "flag_switch_fraction"):
        _number(getattr(cfg, name), name)
    check_model_config(cfg.model, "model.")
    check_loss_config(cfg.loss, "loss.")
