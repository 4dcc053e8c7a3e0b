"""What makes the paper's loss weights learn on a CPU: pose-noise draws vs bigger batches.

Two parts, both printed as JSON:

1. ``cost``: seconds per training step of the learning test's network (32 px, 16
   channels, batch 8 pairs) for each variant, measured interleaved in one process
   so that the ratios hold on a busy machine.
2. ``learning`` (with ``--seeds``): ``kpn train`` of each variant on the learning
   test's data (40 procedural cars, 20 held out, black backgrounds) for the same
   number of images, held-out median rotation error at steps 600 / 800 / 1000 (or
   the equivalent image counts), one run per seed.

Variants: ``k1`` (the paper), ``kK`` (K pose-noise draws), ``aA`` (gradient
accumulation of A micro-batches, 1/A as many steps), ``bB`` (batch B pairs, same).

    python benchmarks/pose_draws.py --cost
    python benchmarks/pose_draws.py --seeds 0 1 2 --variants k1 k32 k128 a4k32 b32k32 --work bench_draws
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

STEPS = 1000  # the learning test's budget, in steps of batch 8
BATCH = 8


def parse_variant(name: str) -> dict[str, int]:
    """``k128`` -> draws 128; ``a4k32`` -> accumulate 4, draws 32; ``b32k32`` -> batch 32, draws 32."""
    m = re.fullmatch(r"(?:a(\d+))?(?:b(\d+))?(?:k(\d+))?", name)
    if not m or not name:
        raise ValueError(f"variant {name!r}: expected e.g. k1, k128, a4k32, b32k32")
    a, b, k = (int(x) if x else None for x in m.groups())
    return {"accumulate": a or 1, "batch": b or BATCH, "draws": k or 1}


def steps_for(v: dict[str, int]) -> int:
    """Steps that see the same number of images as the learning test's 1000 steps of batch 8."""
    return STEPS * BATCH // (v["batch"] * v["accumulate"])


def ensure_data(work: Path) -> tuple[Path, Path]:
    """The learning test's datasets under ``work`` (rendered once)."""
    work.mkdir(parents=True, exist_ok=True)
    train_dir, test_dir = work / "train", work / "test"
    common = ["--category", "car", "--size", "32", "--backgrounds", "none"]
    if not train_dir.exists():
        kpn("render", "--out", str(train_dir), "--models", "40", "--pairs-per-model", "16", "--seed", "1", *common)
    if not test_dir.exists():
        kpn("render", "--out", str(test_dir), "--models", "20", "--pairs-per-model", "10", "--seed", "1001", *common)
    return train_dir, test_dir


def cost(variants: list[str], repeats: int, train_dir: Path) -> dict[str, dict[str, float]]:
    """Median seconds per step of each variant, interleaved."""
    import numpy as np
    import torch

    from kpn_core.config import LossConfig, ModelConfig, TrainConfig
    from kpn_core.data import PairDataset, to_device
    from kpn_core.hardware import autocast_dtype
    from kpn_core.model import KeypointNet
    from kpn_core.train_step import train_step

    torch.set_num_threads(1)
    data = PairDataset(train_dir, size=32)
    amp = autocast_dtype("auto", torch.device("cpu"))
    runs = {}
    for name in variants:
        v = parse_variant(name)
        cfg = TrainConfig(
            model=ModelConfig.small(image_size=32, channels=16, onet_channels=8),
            loss=LossConfig(pose_draws=v["draws"]),
            batch_size=v["batch"],
            accumulate=v["accumulate"],
            flag_switch_fraction=1.0,
        )
        torch.manual_seed(0)
        model = KeypointNet(cfg.model).train().to(memory_format=torch.channels_last)
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        batches = [
            to_device(
                torch.utils.data.default_collate([data[i] for i in range(j, j + v["batch"])]), torch.device("cpu"), True
            )
            for j in range(0, v["batch"] * v["accumulate"], v["batch"])
        ]
        runs[name] = (model, opt, batches, cfg)
    times: dict[str, list[float]] = {n: [] for n in variants}
    for r in range(repeats + 1):
        for name, (model, opt, batches, cfg) in runs.items():
            t = time.perf_counter()
            train_step(model, opt, batches, r, cfg, amp)
            if r:  # the first round warms oneDNN up
                times[name].append(time.perf_counter() - t)
    # seconds per step, and per learning-test budget (same images)
    return {
        n: {"s_per_step": float(np.median(t)), "s_per_budget": float(np.median(t)) * steps_for(parse_variant(n))}
        for n, t in times.items()
    }


def kpn(*args: str) -> None:
    print("$ kpn " + " ".join(args), flush=True)
    subprocess.run([sys.executable, "-m", "kpn_core.cli", *args], check=True)


def learning(variants: list[str], seeds: list[int], work: Path) -> dict:
    train_dir, test_dir = ensure_data(work)
    out = {}
    for name in variants:
        v = parse_variant(name)
        steps = steps_for(v)
        val_every = steps // 10
        for seed in seeds:
            run = work / f"{name}-s{seed}"
            if not (run / "model.safetensors").exists():
                kpn(
                    "train",
                    "--data",
                    str(train_dir),
                    "--val",
                    str(test_dir),
                    "--out",
                    str(run),
                    "--preset",
                    "small",
                    "--size",
                    "32",
                    "--channels",
                    "16",
                    "--onet-channels",
                    "8",
                    "--flag-switch-fraction",
                    "1.0",
                    "--loss-pose",
                    "0.2",
                    "--loss-pose-draws",
                    str(v["draws"]),
                    "--batch",
                    str(v["batch"]),
                    "--accumulate",
                    str(v["accumulate"]),
                    "--steps",
                    str(steps),
                    "--val-every",
                    str(val_every),
                    "--val-pairs",
                    "200",
                    "--workers",
                    "0",
                    "--threads",
                    "1",
                    "--seed",
                    str(seed),
                    "--no-progress",
                )
            rows = [r for r in csv.DictReader((run / "log.csv").open()) if r["val_median_deg"]]
            curve = {int(r["step"]): round(float(r["val_median_deg"]), 1) for r in rows}
            at = [curve.get(round(f * steps)) for f in (0.6, 0.8, 1.0)]
            out[f"{name}-s{seed}"] = {"untrained": curve.get(0), "at_60_80_100_percent": at, "final": at[-1]}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--variants", nargs="+", default=["k1", "k32", "k128", "k512", "a4k32", "b32k32"])
    p.add_argument("--cost", action="store_true", help="measure seconds per step (interleaved)")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--seeds", type=int, nargs="*", default=[], help="train each variant with these seeds")
    p.add_argument("--work", type=Path, default=Path("bench_pose_draws"))
    args = p.parse_args(argv)
    for v in args.variants:
        parse_variant(v)
    result: dict = {"load_average_1min": os.getloadavg()[0]}
    if args.cost:
        result["cost"] = cost(args.variants, args.repeats, ensure_data(args.work)[0])
    if args.seeds:
        result["learning"] = learning(args.variants, args.seeds, args.work)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
