"""``kpn eval``: the paper's pose and keypoint-consistency metrics for a model on a test set."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..checkpoint import load_model, resolve_model_path
from ..eval import evaluate
from ..hardware import resolve_device
from ..report import check_report_dir, write_report
from . import add_inference_flags, add_model_flag


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "eval",
        help="rotation error, orientation accuracy and 3D-SE on a test set",
        description="Predict keypoints for both views of every pair of DIR (O-Net flag, no pose noise), estimate the "
        "relative rotation by Procrustes and compare it with the true one. Writes REPORT/metrics.json, pairs.csv, "
        "errors_hist.png and keypoints_grid.png.",
    )
    add_model_flag(p)
    p.add_argument("--data", required=True, help="test dataset directory (kpn dataset format)")
    p.add_argument("--out", required=True, metavar="REPORT", help="report directory")
    add_inference_flags(p, precision="fp32", batch=32, what="views")
    p.add_argument("--workers", type=int, default=2, help="image-loading processes (default: 2)")
    p.add_argument(
        "--grid", type=int, default=32, metavar="N", help="views in keypoints_grid.png (0: none; default: 32)"
    )
    p.add_argument("--max-pairs", type=int, help="evaluate only the first pairs of pairs.jsonl")
    p.add_argument("--force", action="store_true", help="overwrite an existing report")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    if args.batch < 1:
        raise ValueError(f"--batch must be at least 1, got {args.batch}")
    if args.workers < 0:
        raise ValueError(f"--workers must be at least 0, got {args.workers}")
    if args.max_pairs is not None and args.max_pairs < 1:
        raise ValueError(f"--max-pairs must be at least 1, got {args.max_pairs}")
    out = Path(args.out)
    check_report_dir(out, args.data, force=args.force)
    device = resolve_device(args.device)  # before any work: cuda without a GPU is a one-line error
    model_path = resolve_model_path(args.ckpt)
    model, info = load_model(model_path)
    result = evaluate(
        model,
        args.data,
        device=device,
        batch_size=args.batch,
        precision=args.precision,
        onet_mirror=args.onet_mirror,
        info=info,
        max_pairs=args.max_pairs,
        progress=not args.no_progress,
        workers=args.workers,
    )
    result.metrics["model"]["path"] = str(model_path)
    paths = write_report(result, out, grid=args.grid)
    m = result.metrics
    r = m["rotation_error_deg"]
    orient = "n/a" if m["orientation_accuracy"] is None else f"{100 * m['orientation_accuracy']:.1f}%"
    se = "n/a" if m["3d_se"] is None else f"{m['3d_se']:.4f}"
    print(
        f"{m['pairs']} pairs ({m['views']} views, {m['objects']} objects): rotation error mean {r['mean']:.2f} deg, "
        f"median {r['median']:.2f} deg, acc@15 {100 * r['acc_15']:.1f}%; orientation {orient}; 3D-SE {se} "
        f"({m['inference']['views_per_s'] or 0:.1f} views/s on {args.device})"
    )
    fr = m.get("rotation_error_deg_flags_right")
    if fr and fr["share"] > 0:
        print(f"pairs with both orientation flags right: {100 * fr['share']:.0f}%, rotation error mean "
              f"{fr['mean']:.2f} deg, median {fr['median']:.2f} deg, {100 * fr['over_90']:.1f}% over 90")  # fmt: skip
    if "object_pose_error_deg" in m:
        o = m["object_pose_error_deg"]
        print(f"object pose from one view (keypoint template): rotation error mean {o['mean']:.2f} deg, "
              f"median {o['median']:.2f} deg")  # fmt: skip
    if "confidence" in m:
        c = m["confidence"]
        rho = "n/a" if c["spearman_vs_pair_error"] is None else f"{c['spearman_vs_pair_error']:.2f}"
        med = "n/a" if c["median_error_confident_deg"] is None else f"{c['median_error_confident_deg']:.2f} deg"
        print(f"confidence ({'calibrated' if c['calibrated'] else 'uncalibrated'}): {100 * c['pairs_confident']:.0f}% "
              f"of pairs at or over {c['threshold']:.2f} (median error {med}); Spearman vs error {rho}")  # fmt: skip
    for p in paths.values():
        print(f"wrote {p}")
    return 0
