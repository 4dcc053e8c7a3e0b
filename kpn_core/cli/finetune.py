"""``kpn finetune --real DATA [--ckpt MODEL] --out RUN``: adapt a model (default: the shipped one) to a camera."""
from __future__ import annotations

import argparse
from pathlib import Path

from ..config import TRAINABLE
from ..finetune import DEFAULT_LR, DEFAULT_ONET, DEFAULT_STEPS, DEFAULT_TRAINABLE, ONET_MODES
from . import add_model_flag


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "finetune",
        help="adapt a render-trained model to real images labelled by sfm-labels",
        description="Fine-tune a model on real view pairs with SfM camera poses (from `sfm-labels build`). "
        "The run starts from the model's weights with its own loss weights and a lower learning rate. SfM scenes "
        "have no canonical object frame, so no orientation targets: by default (--onet vote) each sequence is "
        "re-expressed in the object frame that agrees with most of the O-Net's flags on it, and the O-Net trains "
        "on those flags with the keypoint network; --onet frozen keeps the base O-Net. The run directory is a "
        "normal training run: "
        "`kpn eval`, `kpn predict` and --resume work on it.",
    )
    p.add_argument(
        "--real",
        required=True,
        type=Path,
        metavar="DATA",
        help="dataset of real labelled pairs (sfm-labels build --out)",
    )
    add_model_flag(p, "render-trained model")
    p.add_argument("--out", required=True, type=Path, help="run directory for the fine-tuned model")
    p.add_argument(
        "--val", type=Path, default=None, help="held-out real pairs: validation figure (step 0 = the base model)"
    )
    p.add_argument("--steps", type=int, default=DEFAULT_STEPS, help="optimisation steps (default: %(default)s)")
    p.add_argument("--lr", type=float, default=DEFAULT_LR, help="Adam learning rate (default: %(default)s)")
    p.add_argument("--trainable", choices=TRAINABLE, default=DEFAULT_TRAINABLE,
                   help="what trains: all keypoint-net layers, the heads only, or BatchNorm only "
                        "(default: %(default)s, chosen by benchmarks/finetune.py)")
    p.add_argument("--onet", choices=ONET_MODES, default=DEFAULT_ONET,
                   help="vote: the O-Net trains on the flags of each sequence's O-Net-voted object frame; frozen: "
                        "the base O-Net decides the flags (default: %(default)s, chosen by benchmarks/finetune.py)")
    p.add_argument("--batch", type=int, default=None, help="pairs per step (default: the base model's)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N (default: auto)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    p.add_argument("--workers", type=int, default=None, help="data loading processes (default: the base model's)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted fine-tuning run in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from ..checkpoint import resolve_model_path
    from ..finetune import finetune, finetune_config

    model = resolve_model_path(args.ckpt)
    overrides = {k: v for k, v in (("batch_size", args.batch), ("num_workers", args.workers)) if v is not None}
    cfg = finetune_config(model, steps=args.steps, lr=args.lr, trainable=args.trainable, onet=args.onet, **overrides)
    result = finetune(
        model,
        args.real,
        args.out,
        val_dir=args.val,
        cfg=cfg,
        device=args.device,
        resume=args.resume,
        progress=not args.no_progress,
        threads=args.threads,
    )
    line = f"{result.model_path} (step {result.step})"
    if result.val_history:
        first, last = result.val_history[0], result.val_history[-1]
        line += f"; held-out median rotation error {first['median_deg']:.2f} -> {last['median_deg']:.2f} deg"
    print(line)
    return 0
