"""`kpn eval` of one or more models on the issue-14 evaluation sets, as one markdown table.

    .venv/bin/python benchmarks/eval_sets.py --out data/eval14 --models 20        # the sets, once
    .venv/bin/python benchmarks/eval_table.py --models kpn_core/models/default.safetensors \\
        --sets data/eval14 --out reports/eval14

For every model and set a full ``kpn eval`` report goes to ``OUT/<model>/<set>/`` (metrics.json,
pairs.csv, pictures); the table gives, per set, the pairwise rotation error (median / mean /
share over 90 degrees), the O-Net's flag accuracy, the same error over the pairs whose two flags
are right (what the keypoints do when the O-Net does not flip) and the object pose from one view
(keypoint template). docs/models.md's figures are this table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from kpn_core.checkpoint import load_model, resolve_model_path
from kpn_core.eval import evaluate
from kpn_core.report import write_report

SETS = ("a-heldout", "b-fov40", "b-fov15-60", "b-roll30", "c-profile-cars")


def row(metrics: dict) -> dict[str, str]:
    """Table cells of one metrics.json."""
    r = metrics["rotation_error_deg"]
    cells = {"pairs": f"{r['median']:.1f} / {r['mean']:.1f} / {100 * r['over_90']:.1f}%"}
    acc = metrics["orientation_accuracy"]
    cells["O-Net"] = "-" if acc is None else f"{100 * acc:.1f}%"
    fr = metrics.get("rotation_error_deg_flags_right")
    cells["both flags right"] = (
        "-" if not fr or not fr["share"] else
        f"{100 * fr['share']:.0f}%: {fr['median']:.1f} / {fr['mean']:.1f} / {100 * fr['over_90']:.1f}%"
    )  # fmt: skip
    o = metrics.get("object_pose_error_deg")
    cells["object pose"] = "-" if o is None else f"{o['median']:.1f} / {o['mean']:.1f} / {100 * o['over_90']:.1f}%"
    return cells


def model_labels(paths: list[Path]) -> list[str]:
    """One label per model file for the table and its report folder: the file's stem (a run's
    ``model.safetensors``: the run's folder), with the folder above in front where two would be
    equal (``make model``'s last step compares ``RUNS/default`` with ``models/default``); a bare
    file name counts from the working directory."""
    paths = [p.absolute() for p in paths]
    short = [p.parent.name if p.stem == "model" else p.stem for p in paths]
    labels = [f"{p.parent.name}/{s}" if short.count(s) > 1 else s for p, s in zip(paths, short, strict=True)]
    if len(set(labels)) < len(labels):
        raise ValueError(f"--models: two files would share the label {max(labels, key=labels.count)!r}")
    return labels


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", nargs="+", required=True, help="model files (or run directories)")
    ap.add_argument("--sets", type=Path, required=True, help="folder of benchmarks/eval_sets.py's sets")
    ap.add_argument("--names", nargs="+", default=list(SETS), help=f"sets to evaluate (default: {' '.join(SETS)})")
    ap.add_argument("--out", type=Path, required=True, help="report folder (one sub-folder per model and set)")
    ap.add_argument("--onet-mirror", action="store_true", help="flags from mirror-averaged O-Net points")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    missing = [n for n in args.names if not (args.sets / n / "pairs.jsonl").is_file()]
    if missing:
        print(f"error: {args.sets / missing[0]}: no such set (make them with benchmarks/eval_sets.py)", file=sys.stderr)
        return 2
    paths = [resolve_model_path(spec) for spec in args.models]
    try:
        labels = model_labels(paths)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print("| model | set | pairs: median / mean / over 90 | O-Net | both flags right | object pose |")
    print("| --- | --- | --- | --- | --- | --- |")
    for path, name in zip(paths, labels, strict=True):
        model, info = load_model(path)
        for s in args.names:
            result = evaluate(model, args.sets / s, info=info, progress=False, workers=0, onet_mirror=args.onet_mirror)
            result.metrics["model"]["path"] = str(path)
            write_report(result, args.out / name / s)
            c = row(result.metrics)
            print(f"| {name} | {s} | {c['pairs']} | {c['O-Net']} | {c['both flags right']} | {c['object pose']} |",
                  flush=True)  # fmt: skip
    (args.out / "command.json").write_text(json.dumps({"argv": sys.argv}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
