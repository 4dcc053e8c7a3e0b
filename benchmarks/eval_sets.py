"""Evaluation sets that speak for real images (issue 14, item 4), built in one command.

    .venv/bin/python benchmarks/eval_sets.py --out data/eval14              # all sets, 64 px
    .venv/bin/python benchmarks/eval_sets.py --out data/eval14 --trigger    # plus Trigger Rally's car meshes
    kpn eval --ckpt RUN --data data/eval14/a-heldout --out reports/a        # then, per set

Sets (every one but ``a-black`` on the *held-out* part of the background pool, never seen in training):

* ``a-heldout``: procedural cars of a seed no training set uses (``--seed``, default 1014), the
  render defaults (20-degree lens, size +-15%, off-centre +-10%, random lights and materials).
* ``a-black``: the cars and poses of ``a-heldout`` with no photograph behind them (a black
  background): what the backgrounds cost, everything else equal.
* ``b-fov40``, ``b-fov15-60``, ``b-roll30``: the same cars at a 40-degree lens, at a lens drawn
  per view in 15-60 degrees, and with +-30 degrees of camera roll. Through every lens the car
  fills the crop as it does in ``a-heldout`` (as a detector's box would crop it: the camera
  closer, so perspective is stronger); ``b-fov40-far`` keeps the 20-degree lens's distance, so
  the car fills half the crop's width (a test of scale, not of the lens).
* ``c-profile-cars``: cars the generator did not make: extruded side silhouettes of six real body
  types in two colours (:mod:`kpn_core.profile_cars`), with the twelve car landmarks.
* ``c-trigger-cars`` (``--trigger``): the nine rally car meshes of Debian's ``trigger-rally-data``
  (GPL-2+; body and wheels assembled as the game places them), without landmarks (poses only).
* ``d-real-car-photos``: the real photographs of cars that Debian packages ship
  (:mod:`kpn_core.car_photos`: ``opencv-doc``, ``darknet``, ``gimp-help-en``), whole and cut to
  the crop policy's square around the car (``-crop.png``), for ``kpn predict``.

The pool is fetched into ``--pool`` first if it is missing (``kpn backgrounds fetch``). Nothing
here is committed: the sets go to ``--out``. Prints one JSON line per set.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np

from kpn_core.backgrounds import DEFAULT_CACHE, fetch, pool_files
from kpn_core.cameras import framing_distance
from kpn_core.car_photos import fetch_car_photos
from kpn_core.config import DEFAULT_CAMERA_DISTANCE
from kpn_core.crops import crop_and_resize
from kpn_core.data import read_rgb
from kpn_core.photo_sources import download_package
from kpn_core.profile_cars import write_profile_cars
from kpn_core.render import render_dataset
from kpn_core.viz import save_png

# Trigger Rally's axes: +y front, +x the car's right, +z up -> canonical +x front, +y left, +z up.
TRIGGER_TO_CANONICAL = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def trigger_rally_cars(out: Path, debs: Path | None) -> list[Path]:
    """Assemble the cars of trigger-rally-data (body + four wheels, as the .vehicle files place them) as PLY."""
    import trimesh

    with tempfile.TemporaryDirectory() as tmp:
        pkg = download_package("trigger-rally-data", Path(tmp), debs)
        with zipfile.ZipFile(pkg / "usr/share/games/trigger-rally/data.zip") as z:
            z.extractall(Path(tmp) / "data", members=[n for n in z.namelist() if n.startswith("vehicles/")])
        out.mkdir(parents=True, exist_ok=True)
        files = []
        for d in sorted((Path(tmp) / "data/vehicles").iterdir()):
            spec = ET.parse(d / f"{d.name}.vehicle").getroot()
            part, gen = spec.find("part"), spec.find("genparams")
            body = trimesh.load(d / part.get("model"), force="mesh")
            body.apply_scale(float(part.get("scale", "1")))
            body.apply_translation([float(x) for x in part.get("pos", "0, 0, 0").split(",")])
            body.visual = body.visual.to_color()  # texture sampled at the vertices: PLY keeps colours
            wheel = trimesh.load(d / gen.get("wheelmodel"), force="mesh")
            wheel.visual = wheel.visual.to_color()
            parts = [body]
            for w in part.findall("wheel"):
                m = wheel.copy()
                m.apply_scale(float(w.get("radius")) / (max(m.extents[1], m.extents[2]) / 2))
                m.apply_translation(np.array([float(x) for x in w.get("pos").split(",")]) - m.bounds.mean(0))
                parts.append(m)
            car = trimesh.util.concatenate(parts)
            T = np.eye(4)
            T[:3, :3] = TRIGGER_TO_CANONICAL
            car.apply_transform(T)
            path = out / f"{d.name}.ply"
            car.export(path)
            files.append(path)
    return files


def real_car_photos(out: Path, debs: Path | None) -> list[dict]:
    """The real car photographs (kpn_core.car_photos) in ``out``, each also cut to its framed crop
    (``<file stem>-crop.png``, black past the photo's edge) for ``kpn predict``."""
    entries = fetch_car_photos(out, debs)
    for e in entries:
        crop = tuple(e["crop"])
        save_png(out / f"{Path(e['file']).stem}-crop.png", crop_and_resize(read_rgb(out / e["file"]), crop, crop[2]))
    return entries


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--pool", type=Path, default=DEFAULT_CACHE, help="background pool (fetched if missing)")
    ap.add_argument("--debs", type=Path, help="take .deb files from here instead of apt-get download")
    ap.add_argument("--models", type=int, default=40, help="procedural cars per set (default: 40)")
    ap.add_argument("--pairs", type=int, default=10, help="pairs per car (default: 10)")
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--seed", type=int, default=1014, help="procedural seed; must differ from training's")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--trigger", action="store_true", help="also the Trigger Rally car meshes (118 MB download)")
    ap.add_argument("--force", action="store_true", help="replace existing sets")
    args = ap.parse_args()
    pool = args.pool.expanduser()
    if not (pool / "manifest.json").is_file():
        fetch(pool, debs=args.debs)
    heldout = pool / "heldout"
    assert pool_files(pool, "heldout"), f"{pool}: no held-out photos"
    common = dict(
        category="car", size=args.size, backgrounds=str(heldout), workers=args.workers, preview=True, progress=False
    )
    procedural = dict(common, models=args.models, pairs_per_model=args.pairs, seed=args.seed)
    sets = {
        "a-heldout": procedural,
        "a-black": dict(procedural, backgrounds="none"),  # the same cars and poses: a set's draws do not use the photos
        # A fixed lens keeps kpn render's distance; the car framed as at 20 degrees needs it closer
        # (a range of lenses, as b-fov15-60, is framed so per view).
        "b-fov40": dict(procedural, fov_deg=40.0, distance=framing_distance(DEFAULT_CAMERA_DISTANCE, 40.0)),
        "b-fov40-far": dict(procedural, fov_deg=40.0),
        "b-fov15-60": dict(procedural, fov_deg=(15.0, 60.0)),
        "b-roll30": dict(procedural, roll_deg=(-30.0, 30.0)),
    }
    meshes = args.out / "meshes"
    write_profile_cars(meshes / "profile")
    sets["c-profile-cars"] = dict(common, meshes=str(meshes / "profile"), pairs_per_model=args.pairs * 3)
    if args.trigger:
        trigger_rally_cars(meshes / "trigger", args.debs)
        sets["c-trigger-cars"] = dict(common, meshes=str(meshes / "trigger"), pairs_per_model=args.pairs * 4)
    for name, kw in sets.items():
        out = args.out / name
        if out.exists() and not args.force:
            print(json.dumps({"set": name, "out": str(out), "skipped": "exists (--force replaces it)"}))
            continue
        render_dataset(out, overwrite=args.force, **kw)
        n = sum(1 for _ in (out / "pairs.jsonl").open())
        print(json.dumps({"set": name, "out": str(out), "pairs": n, "eval": f"kpn eval --ckpt RUN --data {out}"}))
    photos = real_car_photos(args.out / "d-real-car-photos", args.debs)
    print(json.dumps({"set": "d-real-car-photos", "out": str(args.out / "d-real-car-photos"), "photos": len(photos)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
