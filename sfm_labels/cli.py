"""``sfm-labels``: relative-pose labels for real image sequences (a thin layer over pipeline.build).

Exit status: 0 labels written; 2 bad arguments or input (or any other error); 3
refused by the quality gates; 4 COLMAP crashed or timed out; 130 Ctrl-C; 143 SIGTERM.
The last line on stderr says why; ``-v`` adds the traceback of an error.
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from kpn_core import logs
from kpn_core.errors import run_command

from .build_config import BuildConfig, check_apart
from .camera import CAMERA_MODELS
from .export import write_json
from .gates import GateConfig
from .images import InputError
from .pipeline import Refused, build
from .reconstruct import ReconstructionError

EXIT_OK, EXIT_INPUT, EXIT_REFUSED, EXIT_CRASH = 0, 2, 3, 4


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be positive")
    return v


def build_parser() -> argparse.ArgumentParser:
    d = BuildConfig(out=Path("."))
    parser = argparse.ArgumentParser(
        prog="sfm-labels",
        description="Recover camera poses of an image sequence around a static object with "
        "Structure-from-Motion (pycolmap) and write them as a kpn dataset of labelled pairs.",
        epilog="exit status: 0 labels written, 2 bad arguments or input, 3 refused by the quality gates, "
        "4 COLMAP crashed or timed out. See docs/sfm.md.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    b = sub.add_parser("build", help="reconstruct a sequence and write labelled pairs",
                       description="Reconstruct a sequence and write it as a kpn dataset (source: sfm).")
    src = b.add_argument_group("input")
    src.add_argument("--images", type=Path, help="folder of images (with --video: folder that receives the frames)")
    src.add_argument("--video", type=Path, help="video file; every --every-th frame is used")
    src.add_argument("--every", type=int, default=d.every, help="video frame step (default %(default)s)")
    src.add_argument("--masks", type=Path, help="folder of object masks named like the images (nonzero = object)")
    src.add_argument("--mask-features", choices=("auto", "always", "never"), default=d.mask_features,
                     help="with --masks: extract features inside the masks only always, never, or (auto) when the "
                          "background stays put while the object moves (default %(default)s)")
    b.add_argument("--out", type=Path, required=True, help="output dataset directory (must not exist, see --force)")
    sfm = b.add_argument_group("structure from motion")
    sfm.add_argument("--mapper", choices=("incremental", "global"), default=d.mapper,
                     help="COLMAP incremental or GLOMAP global mapping (default %(default)s)")
    sfm.add_argument("--camera-model", choices=CAMERA_MODELS, default=d.camera_model,
                     help="camera model shared by all images (default %(default)s)")
    sfm.add_argument(
        "--focal", type=_positive_float, help="known focal length in pixels of the input images (held fixed)"
    )
    sfm.add_argument(
        "--max-image-size",
        type=int,
        default=d.max_image_size,
        help="longer image side SfM works at, in pixels; 0 = full size (default %(default)s)",
    )
    sfm.add_argument("--threads", type=int, default=d.threads, help="CPU threads (default: all cores)")
    sfm.add_argument(
        "--timeout",
        type=_positive_float,
        default=d.timeout,
        help="seconds allowed per COLMAP stage (default %(default)g)",
    )
    out = b.add_argument_group("output")
    out.add_argument("--size", type=int, default=d.size, help="side of the stored square views (default %(default)s)")
    out.add_argument(
        "--pairs",
        default=d.pairs,
        help="all | sequential | N (views at most N apart in input order) (default %(default)s)",
    )
    out.add_argument(
        "--margin",
        type=float,
        default=d.margin,
        help="crop padding per side, fraction of the object's size (default %(default)s)",
    )
    out.add_argument("--category", default=d.category, help="category written to meta.json (default %(default)s)")
    out.add_argument("--object", dest="object_id", help="object id of the views (default: the input's name)")
    out.add_argument("--report", type=Path, help="also write report.json here (written even when refused)")
    out.add_argument("--work", type=Path, help="keep COLMAP's workspace (database, models, logs) in this folder")
    out.add_argument("--force", action="store_true", help="replace an existing --out once the new one is complete")
    out.add_argument(
        "--gate",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override a quality-gate threshold, e.g. --gate min_registered_fraction=0.4 (repeatable)",
    )
    out.add_argument("-v", "--verbose", action="store_true", help="log every stage")
    b.set_defaults(func=cmd_build)

    m = sub.add_parser("masks", help="make object masks for a sequence from a box on its first image (GrabCut)",
                       description="Make object masks for --masks: GrabCut on the first image (sorted by name) inside "
                       "--box, then propagated image by image. Writes MASKS/<image stem>.png (255 = object) and a "
                       "contact sheet to check them by eye (default MASKS/preview.png).")
    m.add_argument("--images", type=Path, required=True, help="folder of images, in capture order by name")
    m.add_argument("--box", required=True, metavar="X0,Y0,X1,Y1",
                   help="box around the object in the first image, in its pixels (x0,y0 top-left; x1,y1 exclusive)")
    m.add_argument("--out", type=Path, required=True, help="folder for the masks (must not exist unless --force)")
    m.add_argument("--search", type=int, default=None, metavar="PX",
                   help="how far the object may move between two images, in pixels (default: 5%% of the longer side)")
    m.add_argument("--static", action="store_true",
                   help="fixed camera: pixels that never change are probable background")
    m.add_argument("--preview", type=Path, help="contact sheet PNG (default: OUT/preview.png)")
    m.add_argument("--force", action="store_true", help="write into an existing --out (its masks are replaced)")
    m.set_defaults(func=cmd_masks)
    return parser


def _parse_box(text: str) -> tuple[int, int, int, int]:
    try:
        x0, y0, x1, y1 = (int(round(float(v))) for v in text.split(","))
    except ValueError:
        raise InputError(f"--box {text!r}: expected X0,Y0,X1,Y1 (four numbers)") from None
    return x0, y0, x1, y1


def cmd_masks(args: argparse.Namespace) -> int:
    import cv2

    from .images import IMAGE_SUFFIXES
    from .masks import contact_sheet, propagate

    try:
        if not args.images.is_dir():
            raise InputError(f"--images {args.images}: not a directory")
        if args.out.exists() and not args.force:
            raise FileExistsError(f"{args.out} already exists (pass --force to write into it)")
        box = _parse_box(args.box)
        files = sorted(p for p in args.images.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        images, names = [], []
        for f in files:
            im = cv2.imread(str(f), cv2.IMREAD_COLOR)
            if im is None:
                print(f"sfm-labels: skipping {f.name}: not a readable image", file=sys.stderr)
                continue
            images.append(im)
            names.append(f.stem)
        if not images:
            raise InputError(f"{args.images}: no readable image")
        masks = propagate(images, box, search_px=args.search, use_static=args.static)
    except (InputError, FileExistsError, ValueError) as e:
        return _fail(EXIT_INPUT, str(e))
    args.out.mkdir(parents=True, exist_ok=True)
    for name, mk in zip(names, masks, strict=True):
        tmp = args.out / f".{name}.tmp.png"
        cv2.imwrite(str(tmp), mk.astype("uint8") * 255)
        tmp.replace(args.out / f"{name}.png")
    preview = contact_sheet(args.preview or args.out / "preview.png", images, masks, names)
    empty = [n for n, mk in zip(names, masks, strict=True) if not mk.any()]
    if empty:
        print(f"sfm-labels: warning: empty mask for {', '.join(empty[:5])}{' ...' if len(empty) > 5 else ''}",
              file=sys.stderr)
    share = 100 * sum(mk.mean() for mk in masks) / len(masks)
    print(f"sfm-labels: wrote {len(masks)} masks to {args.out} (object {share:.0f}% "
          f"of the image on average); check them: {preview}", file=sys.stderr)
    return EXIT_OK


def config_from_args(args: argparse.Namespace) -> BuildConfig:
    """The :class:`BuildConfig` of parsed ``build`` arguments."""
    return BuildConfig(
        out=args.out,
        images=args.images,
        video=args.video,
        every=args.every,
        masks=args.masks,
        mapper=args.mapper,
        size=args.size,
        camera_model=args.camera_model,
        focal=args.focal,
        max_image_size=args.max_image_size,
        pairs=args.pairs,
        threads=args.threads,
        category=args.category,
        object_id=args.object_id,
        timeout=args.timeout,
        work=args.work,
        force=args.force,
        margin=args.margin,
        mask_features=args.mask_features,
        gates=GateConfig().override(args.gate),
    )


def _fail(code: int, message: str) -> int:
    print(f"sfm-labels: {message}", file=sys.stderr)
    return code


def cmd_build(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    if args.report is not None:
        if args.report.is_dir():
            raise InputError(f"--report {args.report}: is a folder (give a file name, e.g. report.json)")
        inputs = {"--images": cfg.images if cfg.video is None else None, "--masks": cfg.masks, "--video": cfg.video}
        check_apart(inputs, {"--report": args.report})
    try:
        out, report = build(cfg)
    except Refused as e:
        if args.report:
            write_json(args.report, e.report)
        return _fail(EXIT_REFUSED, "refused: " + "; ".join(e.reasons))
    if args.report:
        write_json(args.report, report)
    rec = report["reconstruction"]
    print(
        f"sfm-labels: wrote {out}: {report['views']['written']} views, {report['pairs']['written']} pairs "
        f"({rec['registered']}/{report['input']['images_used']} images registered, "
        f"{rec['mean_reprojection_error_px']:.2f} px reprojection error)",
        file=sys.stderr,
    )
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    verbose = getattr(args, "verbose", False)
    logs.configure(logging.INFO if verbose else logging.WARNING, fmt="sfm-labels: %(message)s")
    # One error path (kpn_core.errors): a line naming the culprit, the traceback only with -v.
    return run_command("sfm-labels", lambda: args.func(args), verbose,
                       exit_codes=[(ReconstructionError, EXIT_CRASH)])


if __name__ == "__main__":
    sys.exit(main())
