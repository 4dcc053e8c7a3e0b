"""Training throughput: eager float32 against channels_last + bf16 autocast, in one run.

Prints one JSON object per network configuration (JSON Lines) with
``eager_fp32_images_per_s``, ``fast_images_per_s`` and ``speedup``. Each step is
:func:`kpn_core.train_step.train_step` (both views forward, the paper's losses, backward,
gradient clipping, Adam) with the run's default loss configuration; an image is one
view, so a batch of B pairs is 2B images. The two paths train separate copies of the
same initial network, their steps interleaved (so that load from other processes
hits both alike); warm-up steps are excluded; step times are medians.

    .venv/bin/python benchmarks/train_throughput.py                       # CPU: paper 128 and small 64
    .venv/bin/python benchmarks/train_throughput.py --device cuda --batch 32 --steps 30
    .venv/bin/python benchmarks/train_throughput.py --data DATASET        # batches of a kpn dataset

Without ``--data`` the batches are synthetic but well-formed: scikit-image
photographs as views, cameras on a sphere of radius ``DEFAULT_CAMERA_DISTANCE``
looking at the origin, a disc silhouette, flags and O-Net targets projected as
PairDataset does. The compute of a step does not depend on the pixel values. Data
loading is not timed (batches are prepared before timing): this measures the step.
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from inference import cpu_info, photos, run_facts  # noqa: E402  (sibling benchmark script)

from kpn_core.config import DEFAULT_CAMERA_DISTANCE, DEFAULT_FOV_DEG, ModelConfig, TrainConfig  # noqa: E402
from kpn_core.data import to_device  # noqa: E402
from kpn_core.geometry import intrinsics_from_fov, look_at, orientation_points, project, relative_pose, transform_points  # noqa: E402
from kpn_core.model import KeypointNet  # noqa: E402
from kpn_core.train_step import train_step  # noqa: E402


def synthetic_batch(pairs: int, size: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """A PairDataset-shaped batch of ``pairs`` pairs at ``size`` px (see module docstring)."""
    g = torch.Generator().manual_seed(seed)
    imgs = photos(size)
    K = intrinsics_from_fov(DEFAULT_FOV_DEG, size, size).float()
    yy, xx = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    mask = (((xx - (size - 1) / 2) ** 2 + (yy - (size - 1) / 2) ** 2) < (size / 4) ** 2).float()
    batch: dict[str, list] = {}
    cams = {}
    for tag in ("a", "b"):
        az = torch.rand(pairs, generator=g) * 2 * math.pi
        el = torch.rand(pairs, generator=g) * math.radians(40) + math.radians(5)
        eye = DEFAULT_CAMERA_DISTANCE * torch.stack([el.cos() * az.cos(), el.cos() * az.sin(), el.sin()], dim=1)
        T = torch.stack(
            [
                look_at(
                    e.double(), torch.zeros(3, dtype=torch.float64), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
                )
                for e in eye
            ]
        )
        cams[tag] = T
        uv = project(transform_points(T.float(), orientation_points()), K)  # (B, 2, 2)
        idx = torch.randint(len(imgs), (pairs,), generator=g)
        batch[f"image_{tag}"] = imgs[idx]
        batch[f"mask_{tag}"] = mask.expand(pairs, size, size).clone()
        batch[f"K_{tag}"] = K.expand(pairs, 3, 3).clone()
        batch[f"cam_from_world_{tag}"] = T.float()
        batch[f"flag_{tag}"] = (uv[:, 0, 0] > uv[:, 1, 0]).float()
        batch[f"onet_uv_{tag}"] = uv
        batch[f"landmarks_{tag}"] = torch.zeros(pairs, 0, 3)
    batch["T_b_a"] = relative_pose(cams["a"], cams["b"]).float()
    return batch


def dataset_batch(path: str, pairs: int, size: int) -> dict[str, torch.Tensor]:
    """The first ``pairs`` pairs of a kpn dataset, collated."""
    from torch.utils.data import default_collate

    from kpn_core.data import PairDataset

    data = PairDataset(path, size=size)
    if len(data) < pairs:
        raise ValueError(f"{path}: {len(data)} pairs, fewer than the batch of {pairs}")
    return default_collate([data[i] for i in range(pairs)])


def measure(
    cfg_name: str, size: int, pairs: int, steps: int, warmup: int, device: torch.device, data: str | None
) -> dict:
    mcfg = ModelConfig.paper(image_size=size) if cfg_name == "paper" else ModelConfig.small(image_size=size)
    tcfg = TrainConfig(
        model=mcfg, batch_size=pairs, steps=10**6
    )  # late flag switch: the true flag is fed, as early in training
    batch = dataset_batch(data, pairs, size) if data else synthetic_batch(pairs, size)
    torch.manual_seed(0)
    base = KeypointNet(mcfg)
    paths = {}
    for name, channels_last, amp in (("eager_fp32", False, None), ("fast", True, torch.bfloat16)):
        model = copy.deepcopy(base).to(device)
        if channels_last:
            model.to(memory_format=torch.channels_last)
        model.train()
        opt = torch.optim.Adam(model.parameters(), lr=tcfg.lr)
        paths[name] = (model, opt, to_device(batch, device, channels_last), amp)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    times: dict[str, list[float]] = {k: [] for k in paths}
    for step in range(warmup + steps):
        for name, (model, opt, b, amp) in paths.items():
            sync()
            t0 = time.perf_counter()
            out = train_step(model, opt, b, step, tcfg, amp_dtype=amp)
            float(out["loss"])  # forces the step to finish (and catches a non-finite loss below)
            sync()
            if step >= warmup:
                times[name].append(time.perf_counter() - t0)
            if not math.isfinite(float(out["loss"])):
                raise RuntimeError(f"{name}: non-finite loss at step {step}")
    images = 2 * pairs
    med = {k: statistics.median(v) for k, v in times.items()}
    result = {
        "config": cfg_name,
        "image_size": size,
        "batch_pairs": pairs,
        "images_per_step": images,
        "device": str(device),
        "eager_fp32_images_per_s": round(images / med["eager_fp32"], 2),
        "fast_images_per_s": round(images / med["fast"], 2),
        "speedup": round(med["eager_fp32"] / med["fast"], 2),
        "fast": "channels_last + bf16 autocast",
        "timed_steps": steps,
        "data": data or "synthetic",
    }
    result.update(cpu_info() if device.type == "cpu" else {"gpu": torch.cuda.get_device_name(device)})
    result.update(run_facts())
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument(
        "--config", nargs="+", default=None, metavar="NAME:SIZE", help="configurations (default: paper:128 small:64)"
    )
    p.add_argument("--batch", type=int, default=None, help="pairs per step (default: 2 on CPU, 32 on CUDA)")
    p.add_argument("--steps", type=int, default=None, help="timed steps per path (default: 3 on CPU, 30 on CUDA)")
    p.add_argument("--warmup", type=int, default=None, help="untimed steps first (default: 1 on CPU, 5 on CUDA)")
    p.add_argument("--data", help="a kpn dataset to take the batch from (default: synthetic)")
    p.add_argument("--threads", type=int, help="torch.set_num_threads")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    gpu = device.type == "cuda"
    if gpu:
        torch.backends.cudnn.benchmark = True
    configs = args.config or ["paper:128", "small:64"]
    for spec in configs:
        name, _, size = spec.partition(":")
        if name not in ("paper", "small") or not size.isdigit():
            raise SystemExit(f"--config {spec}: expected paper:SIZE or small:SIZE")
        res = measure(
            name,
            int(size),
            args.batch or (32 if gpu else 2),
            args.steps or (30 if gpu else 3),
            args.warmup if args.warmup is not None else (5 if gpu else 1),
            device,
            args.data,
        )
        print(json.dumps(res), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
