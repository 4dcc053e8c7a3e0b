"""Does ``kpn finetune --real`` help? Fine-tune on a shifted domain relabelled as SfM labels; held-out figures.

The base model (default: kpn_core/models/car32-black.safetensors, the 32 px model trained on
procedural cars on black at a 20-degree field of view) meets a domain it has not
seen: other procedural cars (other seeds) rendered at a wider field of view,
optionally over photo backgrounds. Each rendered instance is one "sequence" and is
relabelled exactly as ``sfm-labels build`` labels a real one: written by the same
export code (sfm_labels.export.export_dataset, meta from sfm_labels.export.sfm_meta:
source "sfm", no landmarks, no canonical frame) with its world frame replaced by an
arbitrary rigid frame per sequence, so nothing of the renderer's canonical frame
survives. Fine-tuning uses the train sequences; the figures are on held-out sequences
(other instances), before (the base model) and after, for each choice of what is
trained (all keypoint-net layers, the heads only, BatchNorm only) and for how long.

    python benchmarks/finetune.py --model kpn_core/models/car32-black.safetensors --fov 40 \\
        --modes all,heads,bn --steps 100,200,400 --json runs/finetune.json
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kpn_core.checkpoint import load_model, read_header  # noqa: E402
from kpn_core.data import PairDataset  # noqa: E402
from kpn_core.metrics import rotation_errors_deg, summarize_errors  # noqa: E402
from sfm_labels.export import relabel_as_sfm  # noqa: E402


def held_out_errors(model_path: str | Path, data_dir: Path, pairs: int | None = None) -> dict:
    model, _ = load_model(model_path)
    data = PairDataset(data_dir, size=model.cfg.image_size)
    return summarize_errors(rotation_errors_deg(model, data, torch.device("cpu"), pairs))


def adapt_bn_statistics(model_path: str | Path, data_dir: Path, out: Path, batches: int = 50,
                        batch_size: int = 16) -> Path:
    """BatchNorm statistics only (AdaBN): re-estimate the keypoint net's BN statistics on the new images."""
    from kpn_core.finetune import adapt_batchnorm

    return adapt_batchnorm(model_path, data_dir, out, batches=batches, batch_size=batch_size)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="kpn_core/models/car32-black.safetensors", help="base model file")
    ap.add_argument("--work", type=Path, default=Path("/tmp/kpn-finetune-bench"), help="scratch folder (replaced)")
    ap.add_argument("--fov", type=float, default=40.0, help="field of view of the shifted domain (base: 20)")
    ap.add_argument("--backgrounds", default="none", help="none, builtin (photos) or a folder")
    ap.add_argument("--train-models", type=int, default=40)
    ap.add_argument("--val-models", type=int, default=20)
    ap.add_argument("--pairs-per-model", type=int, default=10)
    ap.add_argument("--seed", type=int, default=900, help="render seed (train: seed, held out: seed + 1)")
    ap.add_argument("--modes", default="all,heads,bn,bn_stats,vote",
                    help="what is trained: all, heads, bn, bn_stats, or vote (all layers and the O-Net, on the flags "
                    "of each sequence's O-Net-voted object frame: kpn_core.voted_frame)")
    ap.add_argument("--steps", default="200", help="comma list of step counts")
    ap.add_argument("--lr", type=float, default=None, help="learning rate (default: kpn finetune's)")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--val-pairs", type=int, default=None, help="held-out pairs evaluated (default: all)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)

    from kpn_core.finetune import DEFAULT_LR, finetune, finetune_config
    from kpn_core.render import PLAIN_LOOK, render_dataset

    torch.set_num_threads(args.threads)
    model_cfg, _ = read_header(args.model)
    size = model_cfg.image_size
    if args.work.exists():
        shutil.rmtree(args.work)
    args.work.mkdir(parents=True)
    t0 = time.perf_counter()
    sets = {}
    for split, seed, n in (("train", args.seed, args.train_models), ("val", args.seed + 1, args.val_models)):
        raw = render_dataset(args.work / f"{split}_render", category="car", models=n,
                             pairs_per_model=args.pairs_per_model,
                             size=size, seed=seed, fov_deg=args.fov, backgrounds=args.backgrounds, progress=False,
                             **PLAIN_LOOK)  # the shipped model's look: only the lens and the cars change
        sets[split] = relabel_as_sfm(raw, args.work / f"{split}_sfm", seed=seed)
    print(f"data: {args.train_models} + {args.val_models} cars x {args.pairs_per_model} pairs at {size} px, "
          f"fov {args.fov:g}, backgrounds {args.backgrounds} ({time.perf_counter() - t0:.0f} s)")
    before = held_out_errors(args.model, sets["val"], args.val_pairs)
    print(f"base model on held-out: median {before['median_deg']:.1f} deg, mean {before['mean_deg']:.1f}")
    lr = args.lr or DEFAULT_LR
    results = {"before": before, "settings": vars(args) | {"lr": lr, "work": str(args.work), "json": str(args.json)},
               "runs": []}
    for mode in args.modes.split(","):
        for steps in [int(s) for s in args.steps.split(",")]:
            run = args.work / f"ft_{mode}_{steps}"
            t = time.perf_counter()
            if mode == "bn_stats":
                path = adapt_bn_statistics(args.model, sets["train"], run / "model.safetensors", batches=steps)
            else:  # "vote": all layers, and the O-Net trained on the flags of the voted object frames
                cfg = finetune_config(args.model, steps=steps, lr=lr, batch_size=args.batch, num_workers=0,
                                      trainable="all" if mode == "vote" else mode, onet="vote" if mode == "vote"
                                      else "frozen", val_every=10**9, checkpoint_every=10**9)
                result = finetune(args.model, sets["train"], run, cfg=cfg, progress=False, threads=args.threads)
                path = result.model_path
            after = held_out_errors(path, sets["val"], args.val_pairs)
            cut_med = 1 - after["median_deg"] / before["median_deg"]
            cut_mean = 1 - after["mean_deg"] / before["mean_deg"]
            row = {"mode": mode, "steps": steps, "after": after, "median_cut": cut_med, "mean_cut": cut_mean,
                   "seconds": round(time.perf_counter() - t, 1)}
            results["runs"].append(row)
            print(f"{mode:8s} {steps:5d} steps: median {before['median_deg']:.1f} -> {after['median_deg']:.1f} deg "
                  f"({100 * cut_med:+.0f}%), mean {before['mean_deg']:.1f} -> {after['mean_deg']:.1f} "
                  f"({100 * cut_mean:+.0f}%) [{row['seconds']:.0f} s]", flush=True)
    results["load"] = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    print(results["load"])
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
