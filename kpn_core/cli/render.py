"""``kpn render``: make a training (or test) dataset of rendered view pairs."""

from __future__ import annotations

import argparse
import dataclasses

from ..render import SPLITS, RenderConfig, render_dataset
from ..shapes import CATEGORIES

_DEFAULTS = RenderConfig()

EPILOG = """\
examples:
  kpn render --category car --out data/cars --models 200 --pairs-per-model 100 --workers 2 --preview
  kpn render --category car --out data/cars_test --models 20 --seed 1        # held-out instances
  kpn render --category chair --out data/chairs --meshes ShapeNetCore.v2/03001627 --split train
  kpn render --category car --out data/cars-black --backgrounds none --fov-deg 15-60 --roll-deg -15 15
      # training data for load-time compositing (AugmentConfig); evaluation sets: benchmarks/eval_sets.py

Each model gets P pairs of two independent random views from the upper hemisphere.
Images go to OUT/images/<object>/vNNN.png, silhouette masks to OUT/masks/...,
cameras and landmarks to OUT/views.jsonl, pairs to OUT/pairs.jsonl (docs/dataset-format.md).
OUT appears only when the whole dataset is written: an interrupted run leaves nothing.
"""


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "render",
        help="render a dataset of view pairs (procedural shapes or your meshes)",
        description="Render pairs of views of one object category with known camera poses, "
        "composited on real photographs, in the kpn dataset format (docs/rendering.md).",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    d = _DEFAULTS
    p.add_argument("--category", required=True, choices=CATEGORIES, help="object category")
    p.add_argument("--out", required=True, help="dataset directory to create")
    p.add_argument(
        "--models",
        type=int,
        default=d.models,
        help="number of object instances (default: 100 procedural; with --meshes: every file, or the first MODELS)",
    )
    p.add_argument(
        "--pairs-per-model", type=int, default=d.pairs_per_model, help="view pairs per instance (default: %(default)s)"
    )
    p.add_argument("--size", type=int, default=d.size, help="image side in pixels (default: %(default)s)")
    p.add_argument(
        "--seed",
        type=int,
        default=d.seed,
        help="random seed; another seed gives other instances (default: %(default)s)",
    )
    p.add_argument(
        "--meshes",
        metavar="DIR",
        default=d.meshes,
        help="render the mesh files under DIR (OBJ/GLB/PLY/OFF/STL, ShapeNet layout) instead of procedural shapes",
    )
    p.add_argument(
        "--split",
        choices=SPLITS,
        default=d.split,
        help=f"with --meshes: all files, or a stable hash split with test = {round(d.test_fraction * 100)}%% "
        "(default: %(default)s)",
    )
    p.add_argument(
        "--backgrounds",
        metavar="DIR|builtin|none",
        default=d.backgrounds,
        help="photos behind the object: builtin (scikit-image's), a directory of images, or none (black) "
        "(default: %(default)s)",
    )
    p.add_argument(
        "--fov-deg",
        type=fov_arg,
        default=d.fov_deg,
        metavar="DEG|MIN-MAX",
        help="horizontal field of view in degrees, or a range per view, e.g. 15-60 (the distance then keeps "
        "the object's framing at 20 degrees) (default: %(default)s)",
    )
    p.add_argument(
        "--distance",
        type=float,
        default=d.distance,
        help="camera distance, object units (longest side 2) (default: %(default)s)",
    )
    p.add_argument(
        "--jitter", type=float, default=d.jitter, help="camera shift after aiming, paper units (default: %(default)s)"
    )
    p.add_argument(
        "--elevation-deg",
        type=float,
        nargs=2,
        metavar=("MIN", "MAX"),
        default=list(d.elevation_deg),
        help="camera elevation range in degrees (default: %(default)s = upper hemisphere)",
    )
    r = p.add_argument_group("domain randomisation (recorded in meta.json)")
    r.add_argument(
        "--scale", type=float, default=d.scale, help="object size varies by 1 +- SCALE (default: %(default)s)"
    )
    r.add_argument(
        "--shift",
        type=float,
        default=d.shift,
        help="object centre off the image centre by up to SHIFT of the side (default: %(default)s)",
    )
    for name, metavar, what in (
        ("roll_deg", ("MIN", "MAX"), "in-plane camera roll range, degrees"),
        ("light_elevation_deg", ("MIN", "MAX"), "key light elevation range, degrees"),
        ("light_intensity", ("MIN", "MAX"), "factor on the directional lights"),
        ("ambient", ("MIN", "MAX"), "ambient light range"),
        ("roughness", ("MIN", "MAX"), "material roughness range"),
        ("metallic", ("MIN", "MAX"), "material metallic range"),
    ):
        r.add_argument(
            "--" + name.replace("_", "-"),
            type=float,
            nargs=2,
            metavar=metavar,
            default=list(getattr(d, name)),
            help=f"{what} (default: %(default)s)",
        )
    r.add_argument(
        "--light-colour", type=float, default=d.light_colour, help="light tint off white, 0-1 (default: %(default)s)"
    )
    r.add_argument(
        "--material-tint",
        type=float,
        default=d.material_tint,
        help="per-instance colour tint, 0-1 (default: %(default)s)",
    )
    p.add_argument("--workers", type=int, default=d.workers, help="render processes (default: %(default)s)")
    p.add_argument(
        "--preview", action="store_true", help="also write OUT/preview.png: sample views with landmarks drawn"
    )
    p.add_argument("--force", action="store_true", help="replace OUT if it exists (once the new dataset is complete)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def fov_arg(text: str) -> float | tuple[float, float]:
    """``20`` -> 20.0; ``15-60`` -> (15.0, 60.0) (fields of view are positive, so '-' separates)."""
    try:
        if "-" in text:
            lo, hi = text.split("-", 1)
            return (float(lo), float(hi))
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected DEG or MIN-MAX, got {text!r}") from None


RANGES = ("elevation_deg", "roll_deg", "light_elevation_deg", "light_intensity", "ambient", "roughness", "metallic")


def config_from_args(args: argparse.Namespace) -> RenderConfig:
    """The RenderConfig the flags describe (every field has a flag of the same name)."""
    names = {f.name for f in dataclasses.fields(RenderConfig)}
    values = {k: v for k, v in vars(args).items() if k in names}
    for name in RANGES:
        values[name] = tuple(values[name])
    return RenderConfig(**values)


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    out = render_dataset(args.out, cfg, overwrite=args.force, progress=not args.no_progress)
    print(f"wrote {out}" + (f" (preview: {out / 'preview.png'})" if cfg.preview else ""))
    return 0
