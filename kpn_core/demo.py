"""``make demo``: the project's main job on its embedded defaults, in about a minute on 2 cores.

    python -m kpn_core.demo --out demo_out

Steps (one function each, so later steps can be added without touching these):

1. :func:`render_step` renders a small car dataset (procedural cars the shipped model never
   saw, with its training's domain randomisation, over the two scikit-image photographs
   its training never put behind a car) with a preview contact sheet of views and landmarks.
2. :func:`eval_step` evaluates the model shipped in ``kpn_core/models`` on it, as
   ``kpn eval`` does: metrics.json, the rotation-error histogram, a keypoint grid.
3. :func:`predict_step` runs the Detector API (``kpn predict``) on a few of the
   images with their intrinsics and writes overlays and JSON.
4. :func:`real_photos_step` runs it on the real photographs of cars that Debian packages ship
   (kpn_core.car_photos: fetched once into ``~/.cache/kpn/car-photos``, about 150 MB of
   packages to download, 700 kB kept), each cut to the crop policy's square around the car,
   and writes a picture of their keypoints, one colour per keypoint, with each confidence.
   Without apt-get or a network it says so and the demo goes on.

Prints where its pictures and numbers went.
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from . import logs
from .car_photos import DEFAULT_CACHE as PHOTO_CACHE
from .checkpoint import SHIPPED_MODEL
from .files import write_json
from .render import RenderConfig, render_dataset
from .shapes import LANDMARK_NAMES

logger = logging.getLogger(__name__)

# Seed 7 instances are disjoint from the shipped model's training instances (seed 1); the
# backgrounds are the builtin photos the background pool holds out (chelsea, rocket), which
# its training never composited behind a car (docs/models.md). Render defaults otherwise:
# size +-15%, off-centre +-10%, random lights and materials, as its training views.
DEMO_RENDER = RenderConfig(
    category="car", models=10, pairs_per_model=10, size=64, seed=7, backgrounds="builtin-heldout", preview=True
)


def render_step(out: Path, cfg: RenderConfig = DEMO_RENDER) -> dict:
    """Render the demo dataset into ``out / "data"`` (replacing an earlier demo's).

    Returns:
        a summary: dataset path, preview path, number of views, pairs and images/s.
    """
    root = out / "data"
    t = time.perf_counter()
    render_dataset(root, cfg, overwrite=True, progress=True)
    seconds = time.perf_counter() - t
    n_views = sum(1 for _ in (root / "views.jsonl").open())
    return {
        "dataset": str(root),
        "preview": str(root / "preview.png"),
        "views": n_views,
        "pairs": n_views // 2,
        "seconds": round(seconds, 2),  # start-up included; benchmarks/render.py measures throughput
    }


def eval_step(out: Path, data: Path, model_path: Path = SHIPPED_MODEL) -> dict:
    """Evaluate ``model_path`` on ``data``; the report goes to ``out / "report"``.

    Returns:
        the headline figures and the paths of metrics.json and the pictures.
    """
    from .checkpoint import load_model
    from .eval import evaluate
    from .report import write_report

    model, info = load_model(model_path)
    result = evaluate(model, data, info=info, precision="auto", progress=True, workers=0)
    paths = write_report(result, out / "report", grid=24)
    m = result.metrics
    return {
        "model": str(model_path),
        "pairs": m["pairs"],
        "median_deg": round(m["rotation_error_deg"]["median"], 2),
        "mean_deg": round(m["rotation_error_deg"]["mean"], 2),
        "orientation_accuracy": m["orientation_accuracy"],
        "metrics": str(paths["metrics"]),
        "histogram": str(paths["histogram"]),
        "grid": str(paths["grid"]),
    }


def predict_step(out: Path, data: Path, model_path: Path = SHIPPED_MODEL, count: int = 4) -> dict:
    """Detector on the first ``count`` views of ``data`` (given their K): overlays and JSON."""
    from .data import read_rgb
    from .dataset import load_dataset
    from .predict import Detector
    from .viz import draw_points, save_png

    dataset = load_dataset(data)
    views = list(dataset.views.values())[:count]
    detector = Detector.from_checkpoint(model_path)
    images = [read_rgb(v.image) for v in views]
    preds = detector(images, K=[v.K for v in views])
    folder = out / "predict"
    overlays = [
        str(save_png(folder / f"{v.id}_keypoints.png", draw_points(img, p.uv, labels=True)))
        for v, img, p in zip(views, images, preds, strict=True)
    ]
    json_path = folder / "predictions.json"
    write_json(json_path, {v.id: p.to_dict() for v, p in zip(views, preds, strict=True)})
    return {"images": len(views), "json": str(json_path), "overlays": overlays}


def real_photos_step(
    out: Path, photos: Path, model_path: Path = SHIPPED_MODEL, tile: int = 192, detector=None
) -> dict:
    """Detector on the real car photos (fetched into ``photos`` if not there yet), each cut to
    its framed crop, with the model's default camera (``detector``: one already loaded from
    ``model_path``).

    Returns:
        the number of photos, the JSON and picture paths, each photo's confidence and flag score, and
        ``on_car``: each photo's :func:`kpn_core.metrics.keypoint_coverage` against its tight
        box around the car, with the medians over the photos.
    """
    import cv2
    import numpy as np

    from .car_photos import fetch_car_photos
    from .crops import crop_and_resize, input_to_model_uv
    from .data import read_rgb
    from .metrics import KEYPOINT_COVERAGE, keypoint_coverage
    from .predict import Detector
    from .viz import contact_sheet, draw_points, save_png

    entries = fetch_car_photos(photos)
    folder = Path(photos).expanduser()
    images = [read_rgb(folder / e["file"]) for e in entries]
    detector = Detector.from_checkpoint(model_path) if detector is None else detector
    preds = detector(images, crop=[tuple(e["crop"]) for e in entries])
    tiles = []
    for img, e, p in zip(images, entries, preds, strict=True):
        crop = tuple(e["crop"])
        view = draw_points(crop_and_resize(img, crop, tile), input_to_model_uv(p.uv, crop, tile))
        cv2.putText(view, f"{p.confidence:.2f}", (4, tile - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 2,
                    cv2.LINE_AA)  # fmt: skip
        tiles.append(view)
    result_dir = out / "real-photos"
    picture = save_png(result_dir / "keypoints.png", contact_sheet(tiles, columns=4))
    json_path = result_dir / "predictions.json"
    write_json(json_path, {e["file"]: {**p.to_dict(), "what": e["what"], "licence": e["licence"]}
                           for e, p in zip(entries, preds, strict=True)})  # fmt: skip
    coverage = {e["file"]: keypoint_coverage(p.uv, e["box"]) for e, p in zip(entries, preds, strict=True)}
    return {
        "photos": len(entries),
        "json": str(json_path),
        "picture": str(picture),
        "confidence": [round(p.confidence, 3) for p in preds],
        "flag_score": [round(p.flag_score, 3) for p in preds],
        "threshold": round(detector.confidence_threshold, 3),
        "on_car": {
            **{k: round(float(np.median([c[k] for c in coverage.values()])), 3) for k in KEYPOINT_COVERAGE},
            "per_photo": {name: {k: round(v, 3) for k, v in c.items()} for name, c in coverage.items()},
        },
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m kpn_core.demo", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="demo_out", help="folder for everything the demo makes (default: %(default)s)")
    args = ap.parse_args(argv)
    logs.configure(logging.INFO)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {"render": render_step(out, DEMO_RENDER)}
    data = Path(summary["render"]["dataset"])
    if SHIPPED_MODEL.is_file():
        summary["eval"] = eval_step(out, data)
        summary["predict"] = predict_step(out, data)
        try:
            summary["real_photos"] = real_photos_step(out, PHOTO_CACHE)
        except (OSError, ValueError) as err:  # no apt-get or network, a cache it cannot write or read: the rest stands
            logger.warning("real car photos skipped: %s", err)
    else:
        logger.warning("no shipped model at %s: skipping evaluation and prediction", SHIPPED_MODEL)
    write_json(out / "summary.json", summary)
    r = summary["render"]
    print(
        f"\nrendered {r['views']} views ({r['pairs']} pairs) of {DEMO_RENDER.models} procedural "
        f"{DEMO_RENDER.category}s "
        f"in {r['seconds']} s (start-up included; `make bench` measures throughput)"
    )
    print(f"  dataset:  {r['dataset']}  (format: docs/dataset-format.md)")
    n_landmarks = len(LANDMARK_NAMES[DEMO_RENDER.category])
    print(f"  pictures: {r['preview']}  (pairs of views with their {n_landmarks} named landmarks)")
    if "eval" in summary:
        e, p = summary["eval"], summary["predict"]
        print(
            f"\nshipped model {e['model']} on {e['pairs']} held-out pairs: median rotation error "
            f"{e['median_deg']} deg, mean {e['mean_deg']} deg (kpn eval)"
        )
        print(f"  numbers:  {e['metrics']}")
        print(f"  pictures: {e['histogram']}  (rotation errors, as the paper's Figure 2)")
        print(f"            {e['grid']}  (keypoints on held-out views, one colour per keypoint)")
        print(f"  predict:  {p['json']} and {len(p['overlays'])} overlays in {Path(p['json']).parent}")
    if "real_photos" in summary:
        r = summary["real_photos"]
        shown = ", ".join(f"{c:.2f}" for c in r["confidence"])
        print(f"\nshipped model on {r['photos']} real photographs of cars (Debian packages; docs/models.md):")
        print(f"  pictures: {r['picture']}  (keypoints, one colour per keypoint; confidence bottom left)")
        print(f"  numbers:  {r['json']}  (confidence {shown}; threshold {r['threshold']})")
        c = r["on_car"]
        print(f"  on the car: {c['in_box']:.0%} of the keypoints in its box, spread over {c['extent_u']:.0%} of its "
              f"width and {c['extent_v']:.0%} of its height (medians over the photos)")
    print(f"  summary:  {out / 'summary.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
