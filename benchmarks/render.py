"""Rendering throughput: images/s at 128x128 with builtin photo backgrounds.

Runs ``kpn_core.render.render_dataset`` end to end (shape generation, EGL render,
compositing, PNG writing, records, atomic commit) into a temporary directory and
prints JSON, for one worker and for one worker per core. Each setting runs twice,
with ``models`` and with ``2 * models`` instances per worker: ``images_per_s`` is
the end-to-end rate of the larger run, ``steady_images_per_s`` the marginal rate
(extra images / extra seconds), which excludes the one-off start-up (imports,
EGL contexts, worker processes). The single-worker run also reports images per
CPU-second of its process (``images_per_cpu_s``), a per-core figure that a busy
shared machine disturbs much less. The goal tracked by the project is
``per_core`` >= 150 images/s.

    python benchmarks/render.py [--models 2] [--pairs-per-model 100] [--category car] [--workers N]
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from kpn_core.render import render_dataset  # noqa: E402


def cpu_seconds() -> float:
    """User + system CPU time of this process (its own threads included)."""
    t = os.times()
    return t.user + t.system


def timed_render(category: str, models: int, pairs: int, size: int, workers: int) -> tuple[float, float]:
    """(wall seconds, CPU seconds of this process) of one render_dataset call."""
    with tempfile.TemporaryDirectory() as tmp:
        t, c = time.perf_counter(), cpu_seconds()
        render_dataset(f"{tmp}/ds", category=category, models=models, pairs_per_model=pairs, size=size,
                       backgrounds="builtin", workers=workers, progress=False)
        return time.perf_counter() - t, cpu_seconds() - c


def measure(category: str, models: int, pairs: int, size: int, workers: int) -> dict:
    timed_render(category, workers, 2, size, workers)  # warm-up: imports, fork server, caches
    m1, m2 = models * workers, 2 * models * workers
    t1, c1 = timed_render(category, m1, pairs, size, workers)
    t2, c2 = timed_render(category, m2, pairs, size, workers)
    n1, n2 = 2 * pairs * m1, 2 * pairs * m2
    steady = (n2 - n1) / (t2 - t1) if t2 > t1 else None  # None: too noisy to tell (a busy machine)
    out = {
        "workers": workers, "images": n2, "seconds": round(t2, 3),
        "images_per_s": round(n2 / t2, 1), "steady_images_per_s": steady and round(steady, 1),
        "per_core": round(n2 / t2 / workers, 1), "steady_per_core": steady and round(steady / workers, 1),
    }
    if workers == 1:
        # Images per CPU-second of the one rendering process: a per-core rate that other
        # jobs on a shared machine disturb far less than wall-clock rates.
        out["images_per_cpu_s"] = round(n2 / c2, 1)
        out["steady_images_per_cpu_s"] = round((n2 - n1) / (c2 - c1), 1) if c2 > c1 else None
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--category", default="car")
    ap.add_argument("--models", type=int, default=2, help="instances per worker in the smaller run")
    ap.add_argument("--pairs-per-model", type=int, default=100)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument(
        "--workers", type=int, default=os.cpu_count() or 1, help="for the parallel run (default: all cores)"
    )
    args = ap.parse_args()
    runs = [measure(args.category, args.models, args.pairs_per_model, args.size, 1)]
    if args.workers > 1:
        runs.append(measure(args.category, args.models, args.pairs_per_model, args.size, args.workers))
    print(
        json.dumps(
            {
                "benchmark": "render",
                "category": args.category,
                "size": args.size,
                "backgrounds": "builtin",
                "cpu_count": os.cpu_count(),
                "load_avg_1min": round(os.getloadavg()[0], 2),
                "runs": runs,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
