"""Inference latency: the eager float32 reference against the fast path, in one run.

Prints one JSON object per configuration (JSON Lines) with ``eager_fp32_ms``,
``fast_ms``, ``speedup``, ``max_keypoint_diff_px`` and the machine. Both paths are timed
on the same inputs, interleaved call by call (so that load from other processes hits
both alike), warm-up excluded; times are medians (``*_min_ms``: the fastest call,
a hint of the unloaded figure when other processes compete for the cores).

    .venv/bin/python benchmarks/inference.py                  # paper net, 128 px, batch 1 and 8
    .venv/bin/python benchmarks/inference.py --sweep --onnx   # + 96 px, small net; + ONNX Runtime
    .venv/bin/python benchmarks/inference.py --model RUN/model.safetensors --device cuda

Without ``--model`` the network is :func:`kpn_core.testing.stand_in_model` (random weights,
BatchNorm calibrated on photographs, peaky matched-filter heads): timing does not
depend on the weights, and keypoint differences are measured on photographs where
its maps are both peaky and multi-modal. Timed frames are the peaky photograph
(the guard's float32 recheck does not run); ``guard_recheck_fraction`` says how often
it ran on the difference photographs and ``fast_ms_when_guard_fires`` what such a
frame costs. For scale, ``unguarded_max_keypoint_diff_px`` is the low-precision path
without its guards, and ``fp32_half_grey_level_noise_max_keypoint_diff_px`` how far
the float32 model itself moves when every pixel changes by up to half a grey level.

FLOPs are counted from the convolutions' shapes (multiply-adds x 2). The bf16 peak
assumes AMX: one TDPBF16PS (16 x 16 x 32 multiply-adds) per 16 cycles per core, i.e.
1024 FLOP/cycle/core, at the nominal clock from /proc/cpuinfo, times the threads used.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch
from torch import nn

from kpn_core.checkpoint import load_model
from kpn_core.config import ModelConfig
from kpn_core.fast import compile_for_inference, resolve_precision
from kpn_core.fused import DEFAULT_TILE, FastKeypointNet
from kpn_core.hardware import cpu_flags
from kpn_core.model import KeypointNet
from kpn_core.photos import sample_photos
from kpn_core.testing import stand_in_model

AMX_BF16_FLOP_PER_CYCLE = 1024
AVX512_FP32_FLOP_PER_CYCLE = 64  # two 16-lane FMA units


def photos(size: int) -> torch.Tensor:
    """(8, 3, size, size): :func:`kpn_core.photos.sample_photos` (smooth random fields without scikit-image)."""
    return sample_photos(size)


def conv_flops(model: KeypointNet, size: int) -> float:
    """FLOPs (2 x multiply-adds) of all convolutions for one size x size image."""
    macs = 0

    def hook(mod: nn.Conv2d, _inp, out):
        nonlocal macs
        macs += out.numel() // out.shape[0] * mod.in_channels // mod.groups * mod.kernel_size[0] * mod.kernel_size[1]

    handles = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, nn.Conv2d)]
    with torch.inference_mode():
        model.cpu().eval()(torch.zeros(1, 3, size, size))
    for h in handles:
        h.remove()
    return 2.0 * macs


def run_facts() -> dict:
    """When and under what a figure was measured: torch version, UTC date, load average."""
    return {
        "torch": torch.__version__,
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%MZ"),
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    }


def cpu_info() -> dict:
    name, mhz = platform.processor(), None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
            elif line.startswith("cpu MHz") and mhz is None:
                mhz = float(line.split(":", 1)[1])
    except OSError:
        pass
    flags = cpu_flags()
    return {
        "cpu": name,
        "cpu_mhz": mhz,
        "logical_cpus": os.cpu_count(),
        "threads": torch.get_num_threads(),
        "amx_bf16": "amx_bf16" in flags,
        "avx512_bf16": "avx512_bf16" in flags,
    }


def time_interleaved(fns: dict, x: torch.Tensor, repeats: int, warmup: int, sync) -> dict[str, list[float]]:
    """Milliseconds per call of each fn, calls interleaved; warm-up calls dropped."""
    times: dict[str, list[float]] = {k: [] for k in fns}
    for i in range(warmup + repeats):
        for name, fn in fns.items():
            sync()
            t0 = time.perf_counter()
            fn(x)
            sync()
            if i >= warmup:
                times[name].append((time.perf_counter() - t0) * 1e3)
    return times


def bench(args, cfg_name: str, size: int, batch: int, model: KeypointNet | None, device: torch.device) -> dict:
    cfg = ModelConfig.paper(image_size=size) if cfg_name == "paper" else ModelConfig.small(image_size=size)
    images = photos(size)
    if model is None:
        model = stand_in_model(cfg, images[:4])
    precision = resolve_precision(args.precision, device)
    t0 = time.perf_counter()
    eager = compile_for_inference(model, device, "fp32")
    fast = compile_for_inference(model, device, precision, tile=args.tile)
    fast(images[:batch].to(device))  # first call: oneDNN primitive creation / cuDNN autotuning
    build_s = time.perf_counter() - t0
    fns = {"eager": eager, "fast": fast}
    if args.onnx and device.type == "cpu":
        fns["onnx"] = compile_for_inference(model, device, "onnx")
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    x = images[:1].repeat(batch, 1, 1, 1).to(device)
    repeats = max(5, args.repeats // batch)
    times = time_interleaved(fns, x, repeats, args.warmup, sync)
    med = {k: statistics.median(v) for k, v in times.items()}

    dev_images = images.to(device)
    ref = eager(dev_images)
    dtype = torch.bfloat16 if precision == "bf16" else torch.float32
    net = FastKeypointNet(model, dtype, tile=args.tile).to(device)
    bare = FastKeypointNet(model, dtype, tile=args.tile, flag_margin_px=0.0, guard_px=0.0).to(device)
    noise = (torch.rand(images.shape, generator=torch.Generator().manual_seed(1)) - 0.5) / 255  # +-half a grey level
    with torch.inference_mode():
        out = net(dev_images)
        rechecks = dict(net.last_rechecks)
        out_bare = bare(dev_images)
    out_noisy = eager((images + noise).clamp(0, 1).to(device))
    diff = (out["uv"] - ref["uv"]).abs().amax(dim=(1, 2))
    # A frame where the keypoint guard fires (if any): its cost, float32 recheck included.
    guarded_ms = None
    for i in range(1, len(images)):
        with torch.inference_mode():
            net(dev_images[i : i + 1])
        if net.last_rechecks["keypoints"]:
            guarded = {"g": lambda x: fast(x)}
            guarded_ms = statistics.median(
                time_interleaved(guarded, dev_images[i : i + 1].repeat(batch, 1, 1, 1), 5, 1, sync)["g"]
            )
            break
    flops = conv_flops(model, size) * batch
    fast_s = med["fast"] / 1e3
    result = {
        "config": cfg_name,
        "image_size": size,
        "batch": batch,
        "device": str(device),
        "precision": precision,
        "tile": args.tile,
        "eager_fp32_ms": round(med["eager"], 2),
        "fast_ms": round(med["fast"], 2),
        "speedup": round(med["eager"] / med["fast"], 2),
        "eager_fp32_min_ms": round(min(times["eager"]), 2),
        "fast_min_ms": round(min(times["fast"]), 2),
        "fast_ms_per_image": round(med["fast"] / batch, 2),
        "fast_fps": round(1e3 * batch / med["fast"], 1),
        "max_keypoint_diff_px": round(float(diff.max()), 4),
        "median_keypoint_diff_px": round(float(diff.median()), 4),
        "max_depth_rel_diff": round(float(((out["z"] - ref["z"]).abs() / ref["z"].abs()).max()), 4),
        "flags_equal": bool(torch.equal(out["flag"], ref["flag"])),
        "guard_recheck_fraction": round(rechecks["keypoints"] / len(images), 3),
        "flag_recheck_fraction": round(rechecks["flag"] / len(images), 3),
        "fast_ms_when_guard_fires": round(guarded_ms, 2) if guarded_ms is not None else None,
        "unguarded_max_keypoint_diff_px": round(float((out_bare["uv"] - ref["uv"]).abs().max()), 4),
        "fp32_half_grey_level_noise_max_keypoint_diff_px": round(float((out_noisy["uv"] - ref["uv"]).abs().max()), 4),
        "diff_images": len(images),
        "build_s": round(build_s, 2),
        "gflop_per_image": round(flops / batch / 1e9, 2),
        "achieved_gflops": round(flops / fast_s / 1e9, 1),
        "repeats": repeats,
        "model": args.model or "stand_in_model (random weights, calibrated BatchNorm, matched-filter heads)",
    }
    if "onnx" in med:
        result["onnx_fp32_ms"] = round(med["onnx"], 2)
        result["onnx_fp32_min_ms"] = round(min(times["onnx"]), 2)
    if device.type == "cpu":
        info = cpu_info()
        result.update(info)
        if info["cpu_mhz"]:
            per_cycle = AMX_BF16_FLOP_PER_CYCLE if precision == "bf16" else AVX512_FP32_FLOP_PER_CYCLE
            peak = per_cycle * info["cpu_mhz"] * 1e6 * info["threads"]
            result["peak_gflops_assumed"] = round(peak / 1e9, 1)
            result["fraction_of_peak"] = round(flops / fast_s / peak, 3)
            result["ms_at_peak"] = round(flops / peak * 1e3, 2)
    else:
        result["gpu"] = torch.cuda.get_device_name(device)
    result.update(run_facts())
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", help="a trained model file (default: a stand-in with the --config shape)")
    p.add_argument("--config", default="paper", choices=("paper", "small"), help="network shape without --model")
    p.add_argument("--size", type=int, default=None, help="image side (default: 128, or the --model's training size)")
    p.add_argument("--batch", type=int, nargs="+", default=[1, 8], help="batch sizes (default: 1 8)")
    p.add_argument("--device", default="cpu")
    p.add_argument(
        "--precision", default="auto", choices=("auto", "bf16", "fp32-fast"), help="fast path precision (default: auto)"
    )
    p.add_argument(
        "--tile",
        type=int,
        default=DEFAULT_TILE,
        help=f"polyphase factor for large dilations, 0: off (default: {DEFAULT_TILE})",
    )
    p.add_argument("--threads", type=int, help="torch.set_num_threads (default: torch's choice)")
    p.add_argument("--repeats", type=int, default=30, help="timed calls at batch 1 (fewer for larger batches)")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--onnx", action="store_true", help="also time the ONNX Runtime path (CPU)")
    p.add_argument(
        "--sweep", action="store_true", help="also the paper net at 96 px and the small net at 128 and 64 px (batch 1)"
    )
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    model = load_model(args.model)[0] if args.model else None
    cfg_name = "trained" if model is not None else args.config
    size = args.size or (model.cfg.image_size if model is not None else 128)
    runs = [(cfg_name, size, b) for b in args.batch]
    if args.sweep and model is None:
        runs += [("paper", 96, 1), ("small", 128, 1), ("small", 64, 1)]
    for cfg, size, batch in runs:
        print(json.dumps(bench(args, cfg, size, batch, model, device)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
