"""Benchmark sfm-labels on larger sequences with exact ground truth; prints one JSON object.

    .venv/bin/python benchmarks/sfm.py                   # both sequences, incremental mapper
    .venv/bin/python benchmarks/sfm.py --mapper global --frames 40 --threads 8

Sequences: a rendered textured car on a textured floor seen from a full 360-degree
orbit (kpn_core.render), and pycolmap's synthetic images. For each: relative-rotation
and translation-direction errors over all pairs (missing pairs count as 180 degrees),
AUC at 5 degrees, registered views, and wall-clock seconds per input image per stage.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from sfm_labels import evaluate, synthetic  # noqa: E402
from sfm_labels.build_config import BuildConfig  # noqa: E402
from sfm_labels.pipeline import build  # noqa: E402


def run(name: str, images: Path, truth: synthetic.GroundTruth, out: Path, args, masks: Path | None = None) -> dict:
    t = time.perf_counter()
    cfg = BuildConfig(out=out, images=images, masks=masks, mapper=args.mapper, threads=args.threads, size=args.size)
    _, report = build(cfg)
    wall = time.perf_counter() - t
    n = report["input"]["images_used"]
    figures = evaluate.evaluate_dataset(out, truth.poses)
    return {
        "sequence": name,
        "images": n,
        "image_size": report["input"]["sfm_image_size"],
        "registered": report["reconstruction"]["registered"],
        **{k: round(v, 4) if isinstance(v, float) else v for k, v in figures.items()},
        "reprojection_error_px": round(report["reconstruction"]["mean_reprojection_error_px"], 4),
        "focal_px": round(report["reconstruction"]["camera"]["focal_px"], 2),
        "true_focal_px": round(float(truth.K[0, 0]), 2),
        "seconds_per_image": round(wall / n, 3),
        "seconds_per_image_by_stage": {k: round(v / n, 3) for k, v in report["timings_s"].items()},
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=36, help="views per sequence (default %(default)s)")
    p.add_argument("--render-size", type=int, default=480, help="rendered image side (default %(default)s)")
    p.add_argument("--mapper", choices=("incremental", "global"), default="incremental")
    p.add_argument("--threads", type=int, default=None, help="COLMAP threads (default: all cores)")
    p.add_argument("--size", type=int, default=128, help="stored view side (default %(default)s)")
    p.add_argument("--only", choices=("orbit", "colmap"), help="run one sequence only")
    p.add_argument(
        "--picture", type=Path, help="copy the orbit's trajectory picture here (docs/images/sfm_trajectory.png)"
    )
    args = p.parse_args(argv)
    results = []
    with tempfile.TemporaryDirectory(prefix="sfm-bench-") as tmp:
        tmp = Path(tmp)
        if args.only in (None, "orbit"):
            truth = synthetic.orbit_sequence(
                tmp / "orbit",
                num_frames=args.frames,
                size=args.render_size,
                arc_deg=360.0 * (args.frames - 1) / args.frames,
                masks_dir=tmp / "orbit_masks",
            )
            results.append(
                run("rendered_orbit_360", tmp / "orbit", truth, tmp / "orbit_out", args, tmp / "orbit_masks")
            )
            if args.picture:
                args.picture.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(tmp / "orbit_out" / "trajectory.png", args.picture)
        if args.only in (None, "colmap"):
            truth = synthetic.colmap_sequence(
                tmp / "colmap", num_frames=args.frames, width=800, height=600, num_points=300
            )
            results.append(run("pycolmap_synthetic", tmp / "colmap", truth, tmp / "colmap_out", args))
    print(json.dumps({"mapper": args.mapper, "threads": args.threads or os.cpu_count(), "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
