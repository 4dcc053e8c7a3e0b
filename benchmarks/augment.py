"""Data loading throughput with load-time compositing and augmentation.

Renders a small car dataset on black (unless ``--data`` names one), then times
``PairDataset`` through a ``DataLoader`` with the training sampler, with and
without ``AugmentConfig()`` (the defaults), for 0 and 2 workers. Prints one JSON
object per setting with ``pairs_per_s`` and ``images_per_s`` (two views a pair),
plus the machine's load: the figures are wall clock, so other jobs on the machine
lower them; ``cpu_ms_per_pair`` (one process, after warm-up) is the load-robust cost.
``--sheet PNG`` also writes a contact sheet: each row is one view in eight consecutive
epochs (the first column is the stored image).

    .venv/bin/python benchmarks/augment.py                      # 64 px training from 128 px renders
    .venv/bin/python benchmarks/augment.py --backgrounds ~/.cache/kpn/backgrounds/train --sheet aug.png
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

sys.path.insert(0, str(Path(__file__).resolve().parent))
from inference import run_facts  # noqa: E402  (sibling benchmark script)

from kpn_core.augment import AugmentConfig  # noqa: E402
from kpn_core.data import PairBatchSampler, PairDataset, read_rgb  # noqa: E402
from kpn_core.render import render_dataset  # noqa: E402
from kpn_core.viz import contact_sheet, save_png  # noqa: E402


def throughput(ds: PairDataset, workers: int, batch: int, batches: int) -> float:
    """Pairs per second over ``batches`` batches after one warm-up batch (workers started)."""
    loader = DataLoader(ds, batch_sampler=PairBatchSampler(len(ds), batch, seed=0), num_workers=workers)
    it = iter(loader)
    next(it)
    t0 = time.perf_counter()
    for _ in range(batches):
        next(it)
    return batches * batch / (time.perf_counter() - t0)


def cpu_ms_per_pair(ds: PairDataset, warm: int = 300, n: int = 600) -> float:
    """CPU milliseconds of this process per pair (ds[i] for n pairs after warm ones): robust to other load."""
    for i in range(warm):
        ds[i]
    t0 = time.process_time()
    for i in range(warm, warm + n):
        ds[i]
    return (time.process_time() - t0) / n * 1e3


def sheet(ds: PairDataset, rows: int, epochs: int = 8) -> np.ndarray:
    """One row per view: stored image, then the view as epochs 0..epochs-1 see it."""
    n, tiles = len(ds), []
    for p in range(rows):
        view = ds.data.views[ds.pairs[p][0]]
        stored = read_rgb(view.image)
        if ds.size is not None and stored.shape[0] != ds.size:
            import cv2

            stored = cv2.resize(stored, (ds.size, ds.size), interpolation=cv2.INTER_AREA)
        tiles.append(stored)
        for e in range(epochs):
            img = ds[e * n + p]["image_a"]
            tiles.append((img.permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8))
    return contact_sheet(tiles, columns=epochs + 1, scale=2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, help="a dataset with masks (default: render 8 cars x 16 pairs on black)")
    ap.add_argument("--render-size", type=int, default=128)
    ap.add_argument("--size", type=int, default=64, help="training image size")
    ap.add_argument("--backgrounds", default="builtin")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--batches", type=int, default=40)
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    ap.add_argument("--sheet", type=Path, help="also write this contact sheet (PNG)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data
        if data is None:
            data = render_dataset(
                Path(tmp) / "cars", category="car", models=8, pairs_per_model=16, size=args.render_size,
                backgrounds="none", progress=False,
            )
        aug = dataclasses.replace(AugmentConfig(), backgrounds=args.backgrounds)
        for name, cfg in (("stored", None), ("augment", aug)):
            ds = PairDataset(data, size=args.size, augment=cfg, seed=0)
            print(json.dumps({"images": name, "cpu_ms_per_pair": round(cpu_ms_per_pair(ds), 2), **run_facts()}))
            for w in args.workers:
                pps = throughput(ds, w, args.batch, args.batches)
                print(json.dumps({
                    "images": name, "workers": w, "size": args.size, "stored_size": ds.data.image_size[0],
                    "backgrounds": args.backgrounds if cfg else None, "pairs_per_s": round(pps, 1),
                    "images_per_s": round(2 * pps, 1), **run_facts(),
                }), flush=True)
        if args.sheet:
            ds = PairDataset(data, size=args.size, augment=aug, seed=0)
            save_png(args.sheet, sheet(ds, rows=min(8, len(ds))))
            print(f"wrote {args.sheet}", file=sys.stderr)


if __name__ == "__main__":
    main()
