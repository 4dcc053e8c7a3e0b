"""Adapting a render-trained model to a real camera: ``kpn finetune --real``.

The real labels come from ``sfm-labels build`` (docs/sfm.md): views of one static
object with SfM camera poses, in the same dataset format as renders. Fine-tuning is
training (kpn_core.train) started from the render-trained weights, with what real
labels can and cannot supervise taken into account:

* the unsupervised losses need only the relative poses, so they apply unchanged
  (the silhouette term is zero where the dataset has no masks);
* an SfM world frame is not the canonical object frame, so there are no true
  orientation flags. ``onet="frozen"``: the O-Net is loaded from the same model file
  and frozen, and feeds the keypoint network its predicted flag, as at inference.
  ``onet="vote"``: each sequence is first re-expressed in the object frame that agrees
  with most of the O-Net's flags on it (kpn_core.voted_frame), and the O-Net then
  trains on those flags with the keypoint network, which is fed them;
* a lower learning rate and a short run keep the render-trained keypoints and adapt
  them to the camera's images rather than relearning them.

The loss weights are the base model's own (from its stored training config), so a
model fine-tunes with the objective it was trained with. Like every trained model file, the
fine-tuned one records its training camera at the network's size as its ``intrinsics``
(kpn_core.train): training reads the network's depths in each view's own camera, so the
``Detector`` must move them to another lens from that camera's, not the renderer's.
"""
from __future__ import annotations

import dataclasses
import logging
import os
import tempfile
from pathlib import Path

from .checkpoint import read_header
from .config import TrainConfig, from_dict
from .dataset import load_dataset
from .train import TrainResult, train

log = logging.getLogger(__name__)

DEFAULT_STEPS = 300  # benchmarks/finetune.py: 300 steps beat 1000 (docs/training.md)
DEFAULT_LR = 3e-4
DEFAULT_TRAINABLE = "all"  # chosen by benchmarks/finetune.py (docs/training.md)
ONET_MODES = ("frozen", "vote")
DEFAULT_ONET = "vote"  # benchmarks/finetune.py: the mean error cut 57% vs 14% frozen (docs/training.md)


def finetune_config(
    model_path: str | os.PathLike,
    steps: int = DEFAULT_STEPS,
    lr: float = DEFAULT_LR,
    trainable: str = DEFAULT_TRAINABLE,
    onet: str = DEFAULT_ONET,
    **overrides,
) -> TrainConfig:
    """The TrainConfig that fine-tunes ``model_path``.

    Args:
        model_path: a model file from ``kpn train`` (its network and loss weights are kept).
        steps, lr: length and Adam learning rate of the fine-tuning run.
        trainable: what trains: ``all`` keypoint-net layers, the ``heads`` only, or the
            BatchNorm layers only (``bn``; kpn_core.train_step.apply_trainable).
        onet: ``vote`` (the O-Net trains on the flags of the voted object frames, which
            :func:`finetune` writes) or ``frozen`` (the base model's O-Net decides the
            flags); ignored for a model without an O-Net.
        overrides: any other TrainConfig field (batch_size, precision, seed, ...).
    Returns:
        the run's configuration, initialised from ``model_path``: the base run's configuration with
        the fields above, and its augmentation less the background compositing (real pairs have
        their own backgrounds).
    """
    if onet not in ONET_MODES:
        raise ValueError(f"onet must be one of {', '.join(ONET_MODES)}, got {onet!r}")
    model_cfg, info = read_header(model_path)
    base = TrainConfig(model=model_cfg)
    if isinstance(info.get("train_config"), dict):
        base = from_dict(TrainConfig, info["train_config"])
    path = str(model_path)
    if not model_cfg.use_onet:  # nothing to freeze or vote with: the flag channel is constant
        onet = "none"
    frozen = onet == "frozen"
    cfg = dataclasses.replace(
        base,
        model=model_cfg,
        init_checkpoint=path,
        onet_mode={"vote": "joint", "frozen": "pretrained", "none": "none"}[onet],
        onet_checkpoint=path if frozen else None,
        supervised=False,
        steps=steps,
        lr=lr,
        trainable=trainable,
        flag_switch_fraction=1.0 if onet == "vote" else 0.0,  # vote: the keypoint net gets the voted flags
        flag_switch_accuracy=None,
        # real pairs have their own backgrounds: no photo is composited behind them (the base run's
        # pool is a path of its own machine anyway); the camera-side augmentation stays
        augment=dataclasses.replace(base.augment, backgrounds="none", background_prob=0.0),
        checkpoint_every=min(base.checkpoint_every, 250),
        val_every=min(base.val_every, 250),
        log_every=min(base.log_every, 25),
    )
    return dataclasses.replace(cfg, **overrides)


def finetune(
    model_path: str | os.PathLike,
    real_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    val_dir: str | os.PathLike | None = None,
    cfg: TrainConfig | None = None,
    **train_kwargs,
) -> TrainResult:
    """Fine-tune a model on real (or any) labelled pairs.

    Args:
        model_path: the render-trained model file.
        real_dir: a kpn dataset, typically from ``sfm-labels build``.
        out_dir: the run directory (as ``kpn train``'s).
        val_dir: optional held-out real pairs for the validation figure; validation
            at step 0 is the base model's error on them.
        cfg: the run's config; default :func:`finetune_config` of ``model_path``.
            When it trains the O-Net (``finetune_config(onet="vote")``), the run trains on
            the O-Net-voted object frames of ``real_dir`` (a copy written next to
            ``out_dir`` for the run and removed after it).
        train_kwargs: passed to :func:`kpn_core.train.train` (device, resume, progress, threads).
    """
    from .checkpoint import resolve_model_path

    model_path = resolve_model_path(model_path)
    cfg = cfg or finetune_config(model_path)
    data = load_dataset(real_dir)
    if data.meta["source"] != "sfm":
        log.info("%s holds %s data, not SfM labels: fine-tuning on it all the same", real_dir, data.meta["source"])
    if not data.pairs:
        raise ValueError(f"{real_dir}: the dataset has no pairs to fine-tune on")
    if cfg.onet_mode != "joint":  # frozen or no O-Net: the SfM frames as they are
        return train(cfg, real_dir, out_dir, val_dir=val_dir, **train_kwargs)
    from .voted_frame import voted_flag_accuracy, write_voted_dataset

    out = Path(out_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=f".{out.name}-voted-", dir=out.parent) as tmp:
        votes = write_voted_dataset(model_path, real_dir, Path(tmp) / "data")
        log.info("the base O-Net agrees with its sequences' voted fronts on %.1f%% of the views",
                 100 * voted_flag_accuracy(votes))
        return train(cfg, Path(tmp) / "data", out_dir, val_dir=val_dir, **train_kwargs)


def adapt_batchnorm(
    model_path: str | os.PathLike,
    data_dir: str | os.PathLike,
    out_path: str | os.PathLike,
    batches: int = 50,
    batch_size: int = 16,
    seed: int = 0,
) -> Path:
    """BatchNorm statistics only (AdaBN): re-estimate the keypoint net's BN statistics on new images.

    No weight changes: the keypoint net runs in training mode (the O-Net in eval mode, as
    at inference) over ``batches`` random batches of views of ``data_dir`` with a
    cumulative average (``momentum=None``), and the model is saved with the new
    statistics at ``out_path``.
    """
    import torch

    from .checkpoint import load_model, resolve_model_path, save_model
    from .data import PairDataset

    model_path = resolve_model_path(model_path)
    model, info = load_model(model_path)
    data = PairDataset(data_dir, size=model.cfg.image_size)
    norms = [m for m in model.backbone.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # cumulative average over all batches
    model.train()
    if model.onet is not None:
        model.onet.eval()
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for _ in range(batches):
            idx = torch.randint(len(data), (batch_size,), generator=g).tolist()
            items = [data[i] for i in idx]
            images = torch.stack([it["image_a"] for it in items] + [it["image_b"] for it in items])
            model(images)
    for m in norms:
        m.momentum = model.cfg.bn_momentum
    model.eval()
    info = {**info, "adapted_batchnorm": {"data": str(data_dir), "batches": batches, "batch_size": batch_size}}
    return save_model(out_path, model, info)
