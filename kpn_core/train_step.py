"""One optimisation step of KeypointNet training, and its pieces.

:func:`train_step` (forward both views, loss, backward, clip, Adam) is the step the loop
in kpn_core.train runs, for the throughput benchmark and anyone building their own loop;
its pieces are which parameters train and in which mode (:func:`apply_trainable`,
:func:`set_train_mode`), where the orientation flag comes from (:func:`uses_true_flag`),
the objective of a pair (:func:`pair_loss`) and the step's pose noise
(:func:`noise_generator`).
"""

from __future__ import annotations

import contextlib
import math

import torch
from torch import Tensor, nn

from .config import TRAINABLE, TrainConfig
from .losses import orientation_term, supervised_loss, total_loss
from .metrics import flag_accuracy
from .model import KeypointNet, forward_pair, onet_outputs


def apply_trainable(model: KeypointNet, trainable: str) -> None:
    """Freeze the keypoint network's parameters that ``trainable`` leaves out (fine-tuning).

    ``all``: every keypoint-net parameter trains; ``heads``: only the keypoint and depth
    heads (the backbone is frozen and keeps its batch-norm statistics); ``bn``: only
    the batch-norm layers (their scales and shifts train, their statistics adapt).
    """
    if trainable not in TRAINABLE:
        raise ValueError(f"trainable must be one of {list(TRAINABLE)}, got {trainable!r}")
    if trainable == "heads":
        model.backbone.requires_grad_(False)
    elif trainable == "bn":
        for name, p in model.named_parameters():
            if not name.startswith("onet."):
                p.requires_grad_(False)
        for m in model.backbone.modules():
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                m.requires_grad_(True)


def set_train_mode(model: KeypointNet, cfg: TrainConfig) -> None:
    """model.train(), except that frozen parts (a pretrained O-Net, a frozen backbone) keep their BN statistics."""
    model.train()
    if cfg.onet_mode == "pretrained" and model.onet is not None:
        model.onet.eval()
    if cfg.trainable == "heads":
        model.backbone.eval()


def uses_true_flag(step: int, cfg: TrainConfig, switched_at: int | None = None) -> bool:
    """Whether step ``step`` feeds the ground-truth orientation flag to the keypoint net.

    Joint O-Net training feeds the true flag for the first ``flag_switch_fraction``
    of the steps and the O-Net's prediction afterwards (the reference code's
    annealed mix is rounded to 0/1, i.e. a hard switch). With
    ``flag_switch_accuracy`` set, the switch waits further, until the loop has seen
    the O-Net's running accuracy pass it (``switched_at``: the step it happened,
    None: not yet). A pretrained O-Net is used from the start; without an O-Net the
    flag channel is constant.
    """
    if cfg.onet_mode != "joint":
        return False
    if step < round(cfg.flag_switch_fraction * cfg.steps):
        return True
    return cfg.flag_switch_accuracy is not None and (switched_at is None or step < switched_at)


def forward_onet_pair(model: nn.Module, batch: dict[str, Tensor]) -> tuple[dict, dict]:
    """The O-Net alone on both views (``onet_only`` stage): dicts with ``onet_uv`` (B, 2, 2) float32
    (and a classifier O-Net's ``onet_logit`` (B,))."""
    net = model.module if hasattr(model, "module") else model
    images = torch.cat([batch["image_a"], batch["image_b"]])
    out = {k: v.float() for k, v in onet_outputs(net.onet(images)).items()}
    B = batch["image_a"].shape[0]
    return {k: v[:B] for k, v in out.items()}, {k: v[B:] for k, v in out.items()}


def pair_loss(
    out_a: dict, out_b: dict, batch: dict, cfg: TrainConfig, generator: torch.Generator | None
) -> tuple[Tensor, dict[str, Tensor]]:
    """The run's objective: unsupervised (paper), supervised baseline, or the O-Net's alone."""
    train_onet = cfg.onet_mode == "joint"
    if cfg.onet_only:
        hw = tuple(batch["image_a"].shape[-2:])
        parts = {"orientation": orientation_term(out_a, out_b, batch, hw, cfg.loss.flag, cfg.loss.flag_softness_px)}
        return cfg.loss.orientation * parts["orientation"], parts
    if cfg.supervised:
        return supervised_loss(out_a, out_b, batch, cfg.loss, orientation=train_onet)
    return total_loss(out_a, out_b, batch, cfg.loss, generator=generator, orientation=train_onet)


def noise_generator(seed: int, rank: int, step: int, device: torch.device) -> torch.Generator:
    """The pose-noise generator of one step on one process: a pure function of its inputs."""
    g = torch.Generator(device=device)
    g.manual_seed((seed * 1_000_003 + rank) * 10_000_019 + step)
    return g


def train_step(
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    batch: dict[str, Tensor] | list[dict[str, Tensor]],
    step: int,
    cfg: TrainConfig,
    amp_dtype: torch.dtype | None = None,
    rank: int = 0,
    true_flag: bool | None = None,
) -> dict[str, Tensor]:
    """One optimisation step: forward both views, loss, backward, clip, Adam.

    With a list of batches (gradient accumulation) the gradient is the mean of the
    micro-batches' gradients, as one batch of their total size would give (batch
    norm statistics stay per micro-batch). Under DDP only the last micro-batch
    all-reduces.

    Args:
        model: KeypointNet (or its DDP wrapper) in training mode.
        optimizer: over the trainable parameters.
        batch: a PairDataset batch already on the model's device, or a list of them.
        step: global step index (selects the flag source and the pose noise).
        cfg: the run's config.
        amp_dtype: autocast dtype for the network, or None for float32.
        rank: process rank (decorrelates the pose noise across processes).
        true_flag: feed the true orientation flag (None: :func:`uses_true_flag` of the step).
    Returns:
        detached scalars, means over the micro-batches: ``loss``, each loss part,
        ``onet_accuracy`` (when the O-Net ran) and ``grad_norm`` (before clipping).
    """
    batches = batch if isinstance(batch, list) else [batch]
    if true_flag is None:
        true_flag = uses_true_flag(step, cfg)
    device = batches[0]["image_a"].device
    generator = noise_generator(cfg.seed, rank, step, device)
    optimizer.zero_grad(set_to_none=True)
    sums: dict[str, Tensor] = {}
    for i, micro in enumerate(batches):
        last = i == len(batches) - 1
        sync = contextlib.nullcontext() if last or not hasattr(model, "no_sync") else model.no_sync()
        with sync:
            with torch.autocast(device.type, dtype=amp_dtype or torch.float32, enabled=amp_dtype is not None):
                if cfg.onet_only:
                    out_a, out_b = forward_onet_pair(model, micro)
                else:
                    out_a, out_b = forward_pair(model, micro, true_flag)
            try:
                total, parts = pair_loss(out_a, out_b, micro, cfg, generator)
            except torch.linalg.LinAlgError:  # the CPU SVD of Procrustes refuses non-finite keypoints
                raise FloatingPointError(f"non-finite keypoints at step {step}: the weights have diverged") from None
            (total / len(batches)).backward()
        if "onet_uv" in out_a:
            acc = flag_accuracy(out_a["onet_uv"], micro["flag_a"]) + flag_accuracy(out_b["onet_uv"], micro["flag_b"])
            parts = {**parts, "onet_accuracy": 0.5 * acc}
        for k, v in {"loss": total, **parts}.items():
            sums[k] = sums.get(k, 0.0) + v.detach() / len(batches)
    params = [p for group in optimizer.param_groups for p in group["params"]]
    grad_norm = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
    optimizer.step()
    return {**sums, "grad_norm": grad_norm.detach()}


def learning_rate(step: int, cfg: TrainConfig) -> float:
    """Adam's rate at 0-based ``step`` of a run of ``cfg.steps`` steps.

    ``constant``: ``cfg.lr``. ``cosine``: ``cfg.lr`` until ``lr_decay_start``, then
    ``lr_min + (lr - lr_min) (1 + cos(pi t)) / 2`` with ``t`` going from 0 there to 1 at
    the last step (``steps - 1``), where ``lr_min = lr_min_ratio * lr``.
    """
    if cfg.lr_schedule == "constant":
        return cfg.lr
    last = cfg.steps - 1
    span = last - cfg.lr_decay_start
    t = 0.0 if span <= 0 else min(1.0, max(0.0, (step - cfg.lr_decay_start) / span))
    low = cfg.lr_min_ratio * cfg.lr
    return low + (cfg.lr - low) * 0.5 * (1.0 + math.cos(math.pi * t))
