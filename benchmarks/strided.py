"""The full-resolution network against the strided one (ModelConfig.stride), side by side.

Both are the shipped model's shape (``--preset small``, 12 keypoints, 64 px, the shipped
training's loss weights and 128 pose-noise draws); the full-resolution network has the
shipped dilations (2,4,8,16,2,4,8,16), the strided one folds 2 x 2 pixel blocks into
channels and runs the 32 px model's dilations (1,2,4,8,1,2,4,8) at half the size, which
covers the same part of the image. Two figures per network, measured interleaved (so
that load from other processes hits both alike), medians after warm-up:

* a training step (:func:`kpn_core.train_step.train_step`: both views, losses, backward,
  Adam) of ``--batch`` pairs, float32 as ``kpn train`` runs on a CPU without AMX;
* an inference call on one crop (:func:`kpn_core.fast.compile_for_inference`,
  ``--precision``), what the Detector and the ROS node pay per detected object;
* with ``--models FULL STRIDED`` (two trained model files), also one 640x480 frame through
  the :class:`kpn_core.predict.Detector` (scikit-image's astronaut resized: crop, network,
  confidence, object pose, covariance), what ``kpn predict`` and the node pay per frame.

The training and crop figures use stand-in weights (kpn_core.testing.stand_in_model): the
compute does not depend on them. Prints one JSON object with both networks' times and the ratios.

    .venv/bin/python benchmarks/strided.py --threads 1
    # the full-resolution model against the strided one (the shipped default's keypoint network):
    M=kpn_core/models
    .venv/bin/python benchmarks/strided.py --threads 1 \
        --models $M/car64-full.safetensors $M/car64-strided-points.safetensors
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from inference import cpu_info, photos, run_facts  # noqa: E402  (sibling benchmark scripts)
from train_throughput import synthetic_batch  # noqa: E402

from kpn_core.config import LossConfig, ModelConfig, TrainConfig  # noqa: E402
from kpn_core.fast import compile_for_inference  # noqa: E402
from kpn_core.testing import stand_in_model  # noqa: E402
from kpn_core.train_step import train_step  # noqa: E402

NETWORKS = {
    "full": dict(dilations=(2, 4, 8, 16, 2, 4, 8, 16), stride=1),
    "strided": dict(dilations=(1, 2, 4, 8, 1, 2, 4, 8), stride=2),
}


def interleaved_medians(calls: dict[str, Callable[[int], object]], repeats: int, warmup: int) -> dict[str, float]:
    """Median ms of each ``calls[name](i)``, the names taking turns (load from other processes hits
    all alike), the first ``warmup`` rounds not timed."""
    times: dict[str, list[float]] = {k: [] for k in calls}
    for i in range(warmup + repeats):
        for name, call in calls.items():
            t0 = time.perf_counter()
            call(i)
            if i >= warmup:
                times[name].append(1e3 * (time.perf_counter() - t0))
    return {k: statistics.median(v) for k, v in times.items()}


def detector_frame_ms(paths: list[str], calls: int, precision: str) -> dict[str, float]:
    """Median ms of one 640x480 frame through the Detector of each model file, interleaved."""
    import cv2
    from skimage import data

    from kpn_core.predict import Detector

    frame = np.ascontiguousarray(cv2.resize(data.astronaut(), (640, 480), interpolation=cv2.INTER_AREA))
    detectors = {}
    for name, path in zip(NETWORKS, paths, strict=True):
        det = Detector.from_checkpoint(path, precision=precision)
        if (det.model.cfg.stride > 1) != (name == "strided"):
            raise SystemExit(f"--models: {path} is not a {name} network (stride {det.model.cfg.stride})")
        detectors[name] = det
    return interleaved_medians({k: lambda i, d=d: d(frame) for k, d in detectors.items()}, calls, warmup=5)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=int, default=8, help="pairs per training step (default: 8, the shipped run's)")
    p.add_argument("--steps", type=int, default=6, help="timed training steps per network (default: 6)")
    p.add_argument("--calls", type=int, default=40, help="timed inference calls per network (default: 40)")
    p.add_argument("--precision", default="auto", help="inference path (default: auto, the Detector's)")
    p.add_argument("--threads", type=int, help="torch.set_num_threads")
    p.add_argument("--models", nargs=2, metavar=("FULL", "STRIDED"), help="model files for the Detector figure")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    size = 64
    batch = synthetic_batch(args.batch, size)
    crops = photos(size)
    cfg = {}
    for name, shape in NETWORKS.items():
        mcfg = ModelConfig.small(num_keypoints=12, **shape)
        cfg[name] = TrainConfig(model=mcfg, loss=LossConfig(pose=1.0, pose_draws=128), batch_size=args.batch)

    trainers = {}
    for name in NETWORKS:
        torch.manual_seed(0)
        model = stand_in_model(cfg[name].model, crops).train()
        trainers[name] = (model, torch.optim.Adam(model.parameters(), lr=1e-3))

    def train_call(name: str) -> Callable[[int], object]:
        model, opt = trainers[name]
        return lambda step: float(train_step(model, opt, batch, step, cfg[name])["loss"])  # float: the step ends

    step = {k: v / 1e3 for k, v in interleaved_medians({k: train_call(k) for k in NETWORKS}, args.steps, 1).items()}

    infer = {
        name: compile_for_inference(stand_in_model(cfg[name].model, crops), "cpu", args.precision)
        for name in NETWORKS
    }
    one = crops[:1].contiguous()
    with torch.inference_mode():
        call = interleaved_medians({k: lambda i, f=f: f(one) for k, f in infer.items()}, args.calls, warmup=5)

    frame_ms = detector_frame_ms(args.models, args.calls, args.precision) if args.models else None
    result = {
        "image_size": size,
        "batch_pairs": args.batch,
        "train_step_s": {k: round(v, 3) for k, v in step.items()},
        "train_speedup": round(step["full"] / step["strided"], 2),
        "inference_precision": args.precision,
        "inference_ms_per_crop": {k: round(v, 2) for k, v in call.items()},
        "inference_speedup": round(call["full"] / call["strided"], 2),
        "parameters": {
            k: sum(p.numel() for p in trainers[k][0].parameters()) for k in NETWORKS
        },
        **(
            {
                "detector_ms_per_640x480_frame": {k: round(v, 2) for k, v in frame_ms.items()},
                "detector_speedup": round(frame_ms["full"] / frame_ms["strided"], 2),
                "models": dict(zip(NETWORKS, args.models, strict=True)),
            }
            if frame_ms
            else {}
        ),
        "timed_steps": args.steps,
        "timed_calls": args.calls,
    }
    result.update(cpu_info())
    result.update(run_facts())
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
