"""``kpn calibrate``: a model's keypoint template and confidence score (kpn_core.calibrate)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..checkpoint import load_model, replace_onet, resolve_model_path, save_model
from ..photos import background_files


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "calibrate",
        help="fit a model's confidence score (and keypoint template) on held-out renders and photos",
        description="Run a trained model over held-out rendered views of its category (positives, with true poses) "
        "and random crops of photographs without the object (negatives); write a copy of the model file holding "
        "the keypoint template (for object poses from one image) and the confidence model with its threshold. "
        "Prints the AUROC of the confidence for object views vs photo crops (on the data it was fitted on; "
        "--check-data and --check-negatives give the same figures on other views and photos).",
    )
    p.add_argument("model", metavar="MODEL", help="model file: RUN/model, RUN/model.safetensors or RUN")
    p.add_argument("--data", required=True, type=Path, help="held-out rendered dataset of the model's category")
    p.add_argument(
        "--negatives",
        default="builtin",
        help="photographs without the object: 'builtin' or a folder (default: builtin)",
    )
    p.add_argument("--out", required=True, type=Path, help="the calibrated model file to write (must not exist)")
    p.add_argument("--crops-per-photo", type=int, default=24, help="random crops per negative photo (default: 24)")
    p.add_argument("--max-views", type=int, default=512, help="rendered views used (default: 512)")
    p.add_argument("--onet", type=Path, default=None, metavar="ONET",
                   help="put the O-Net of this model file or run into the copy (one of kpn train --onet-only, trained "
                   "apart from MODEL's keypoint network) and fit the confidence to it; recorded under onet_from")
    p.add_argument("--note", default=None, metavar="TEXT",
                   help="what the model is and how it was made, for whoever loads the file: stored in its info as "
                   "note (a shipped model's card in one line)")
    p.add_argument("--retemplate", action="store_true", help="recompute the keypoint template even if the file has one")
    p.add_argument("--seed", type=int, default=0, help="seed of the photo crops")
    p.add_argument("--max-false-positive-rate", type=float, default=None, metavar="RATE",
                   help="choose the threshold that lets at most this share of the photo crops through, with the "
                   "most object views over it (a robot's false-alarm budget, e.g. 0.02); default: the threshold "
                   "with the best balanced accuracy")
    p.add_argument("--check-data", type=Path, default=None,
                   help="other rendered views of the category: report the held-out AUROC on them (under held_out)")
    p.add_argument("--check-negatives", default=None,
                   help="other photographs for the held-out check: 'builtin' or a folder (default: --negatives)")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from ..calibrate import calibrate_model

    out = args.out if args.out.suffix == ".safetensors" else args.out.with_name(args.out.name + ".safetensors")
    if out.exists():
        raise FileExistsError(f"{out}: exists; choose another --out (a model file is never overwritten)")
    for name in ("crops_per_photo", "max_views"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
    rate = args.max_false_positive_rate
    if rate is not None and not 0.0 <= rate < 1.0:
        raise ValueError(f"--max-false-positive-rate must be in [0, 1), got {rate}")
    model, info = load_model(resolve_model_path(args.model))
    if args.onet:
        info = replace_onet(model, info, resolve_model_path(args.onet))
    result = calibrate_model(
        model,
        info,
        args.data,
        background_files(args.negatives),
        crops_per_photo=args.crops_per_photo,
        max_views=args.max_views,
        retemplate=args.retemplate,
        seed=args.seed,
        max_false_positive_rate=rate,
    )
    path = save_model(out, model, {**result.info, **({"note": args.note} if args.note else {})})
    report = {"model": str(path), **result.report}
    if args.check_data:
        from ..calibrate import held_out_check

        negatives = background_files(args.check_negatives or args.negatives)
        report["held_out"] = held_out_check(model, result.info, args.check_data, negatives,
                                            crops_per_photo=args.crops_per_photo, max_views=args.max_views,
                                            seed=args.seed + 1)
    print(json.dumps(report, allow_nan=False))
    return 0
