"""The shipped model on real photographs: confidence of the car photos against photos without a car.

    .venv/bin/python benchmarks/real_photos.py --models kpn_core/models/default.safetensors [...] --out reports/real

For each model (one JSON line each): the confidence of every real car photo of
:mod:`kpn_core.car_photos` cut to the crop policy's square (``framed``: the car's long side at the
renders' 77% of the crop) and to the tight square around the car (``tight``: as a detector's box,
larger than training ever showed a car), the confidence of scikit-image's photographs without a
car (:data:`kpn_core.car_photos.NO_CAR_PHOTOS`, centred square crops as the node takes a frame),
and for both framings the AUROC of car photos against those (the chance that a car photo scores
above a photo without one; ties count half) and the share over the model's threshold; for the
framed crops also each photo's flag score (the node's ``min_flag_score`` compares it). Writes
the keypoint picture of the framed crops (as ``make demo``) to ``OUT/<model>/real-photos/``.
The photos are fetched once into ``--photos`` (``apt-get download``, or ``--debs``).

``on_car`` says whether the framed crops' keypoints lie on the car and spread over it
(:func:`kpn_core.metrics.keypoint_coverage` against each photo's tight box around the car, medians
over the photos): the share inside the box, and the keypoints' range over the box's width and
height. ``--renders DIR`` measures the same on a render set's views (each view's silhouette box,
and the share on the silhouette itself), the reference for what "spread over the car" is when the
model works: issue 14's "on the car and spread over it", in numbers.

``flag_by_margin`` is the O-Net's flag on each photo framed with the margins of
:data:`FLAG_MARGINS` around the car's box (0.3 is the crop policy's): a flag that changes with
the framing is one the O-Net is guessing; ``flag_steady`` counts the photos whose flag does not.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from kpn_core.car_photos import DEFAULT_CACHE, NO_CAR_PHOTOS, fetch_car_photos, framed_crop, no_car_photo
from kpn_core.confidence import auroc
from kpn_core.data import read_pixels, read_rgb
from kpn_core.dataset import load_dataset
from kpn_core.demo import real_photos_step
from kpn_core.metrics import keypoint_coverage, mask_box, spaced_indices
from kpn_core.predict import Detector


def render_coverage(det: Detector, root: Path, max_views: int = 200) -> dict[str, float]:
    """Medians of :func:`keypoint_coverage` over a render set's views (whole image as crop; silhouette box, mask)."""
    data = load_dataset(root)
    ids = list(data.views)
    pixels = [read_pixels(data.views[ids[i]]) for i in spaced_indices(len(ids), max_views)]
    preds = det([rgb for rgb, _ in pixels])
    rows = [keypoint_coverage(p.uv, mask_box(m), m) for p, (_, m) in zip(preds, pixels, strict=True)]
    return {"views": len(rows), **{k: round(float(np.median([r[k] for r in rows])), 3) for k in rows[0]}}


FLAG_MARGINS = (0.1, 0.2, 0.3, 0.4, 0.5)


def flag_by_margin(det: Detector, cars: list[np.ndarray], entries: list[dict]) -> dict:
    """Each photo's O-Net flag at every margin of FLAG_MARGINS (a string of 0/1), and how many keep one flag."""
    flags = np.array([[p.flag for p in det(cars, crop=[framed_crop(e["box"], m) for e in entries])]
                      for m in FLAG_MARGINS])  # (margins, photos)  # fmt: skip
    return {
        "margins": list(FLAG_MARGINS),
        "flags": {e["file"]: "".join(map(str, flags[:, i])) for i, e in enumerate(entries)},
        "flag_steady": int((flags == flags[:1]).all(axis=0).sum()),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", nargs="+", type=Path, required=True, help="model files to compare")
    ap.add_argument("--out", type=Path, required=True, help="folder for the pictures")
    ap.add_argument("--photos", type=Path, default=DEFAULT_CACHE, help="the car photos' folder (default: %(default)s)")
    ap.add_argument("--debs", type=Path, help="take .deb files from here instead of apt-get download")
    ap.add_argument("--renders", type=Path, help="a render set (with masks) to measure on_car on, for reference")
    args = ap.parse_args()
    stems = [m.stem for m in args.models]
    if len(set(stems)) < len(stems):
        ap.error(f"--models: two files named {max(stems, key=stems.count)!r} would share a picture folder in --out")
    entries = fetch_car_photos(args.photos, args.debs)
    cars = [read_rgb(args.photos.expanduser() / e["file"]) for e in entries]
    no_cars = [no_car_photo(n) for n in NO_CAR_PHOTOS]
    for model in args.models:
        det = Detector.from_checkpoint(model)
        framed = real_photos_step(args.out / model.stem, args.photos, model, detector=det)
        tight = [p.confidence for p in det(cars, crop=[framed_crop(e["box"], 0.0) for e in entries])]
        negative = np.array([p.confidence for p in det(no_cars)])
        row = {"model": str(model), "threshold": round(det.confidence_threshold, 3), "picture": framed["picture"]}
        for name, conf in (("framed", np.array(framed["confidence"])), ("tight", np.array(tight))):
            row[name] = {
                "confidence": dict(zip([e["file"] for e in entries], np.round(conf, 3).tolist(), strict=True)),
                "median": round(float(np.median(conf)), 3),
                "auroc_vs_no_car": round(auroc(conf, negative), 3),
                "over_threshold": round(float(np.mean(conf >= det.confidence_threshold)), 3),
            }
        row["framed"]["flag_score"] = dict(zip([e["file"] for e in entries], framed["flag_score"], strict=True))
        row["flag_by_margin"] = flag_by_margin(det, cars, entries)
        row["on_car"] = framed["on_car"]
        if args.renders is not None:
            row["on_car_renders"] = {"data": str(args.renders), **render_coverage(det, args.renders)}
        row["no_car"] = {
            "confidence": dict(zip(NO_CAR_PHOTOS, np.round(negative, 3).tolist(), strict=True)),
            "median": round(float(np.median(negative)), 3),
            "over_threshold": round(float(np.mean(negative >= det.confidence_threshold)), 3),
        }
        print(json.dumps(row))
    return 0


if __name__ == "__main__":
    sys.exit(main())
