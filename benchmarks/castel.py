"""sfm-labels on a real sequence: ViSP's castel, an object moved before a fixed RGB-D camera.

Fetches Debian's visp-images-data (apt-get download + dpkg -x, into $KPN_DATA_CACHE or
~/.cache/kpn; GPL-2, Inria: nothing of it is committed), derives object masks and
reference relative rotations from the depth images alone (sfm_labels.castel: depth
that moved, ICP), then runs ``sfm-labels build`` with the masks and without them and
compares the relative rotations of every pair of registered frames with the reference.

    python benchmarks/castel.py --threads 2 [--every 2] [--runs masks,nomasks,blackout,grabcut] \
        [--picture docs/images/castel_trajectory.png]
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from itertools import combinations
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sfm_labels import castel, cli  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", type=Path, default=None, help="where the Debian package is unpacked")
    ap.add_argument("--work", type=Path, default=Path("/tmp/kpn-castel"), help="scratch folder (replaced)")
    ap.add_argument("--every", type=int, default=1, help="use every N-th of the 30 frames")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", default="masks,nomasks",
                    help="comma list of masks (depth-derived), nomasks, blackout (background blacked out by the "
                         "masks), grabcut (masks from sfm_labels.masks and --box)")
    ap.add_argument("--box", default="30,20,640,480", help="first-frame box for the grabcut run (x0,y0,x1,y1)")
    ap.add_argument("--picture", type=Path, help="copy the masked run's trajectory.png here")
    ap.add_argument("--masks-picture", type=Path, help="write a contact sheet of the depth-derived masks here")
    ap.add_argument("--json", type=Path, help="write the figures here")
    args = ap.parse_args(argv)

    folder = castel.fetch(args.cache)
    frames = list(range(0, castel.NUM_FRAMES, args.every))
    seq = castel.load(folder, frames)
    t0 = time.perf_counter()
    masks = castel.object_masks(seq)
    pairs = list(combinations(range(len(frames)), 2))
    ref, info = castel.reference_motion(seq, pairs)
    ang = np.array([np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1))) for T in ref.values()])
    rmse = np.array([i["rmse_m"] for i in info.values()]) * 1000
    result = {"frames": len(frames), "pairs": len(pairs),
              "reference": {"seconds": round(time.perf_counter() - t0, 1),
                            "relative_rotation_deg": {"median": float(np.median(ang)), "max": float(ang.max())},
                            "icp_rmse_mm": {"median": float(np.median(rmse)), "max": float(rmse.max())},
                            "mask_fraction": float(masks.mean())},
              "runs": {}}
    print(f"reference: {len(pairs)} pairs, true relative rotation median {np.median(ang):.2f} deg "
          f"(max {ang.max():.1f}); ICP point-to-plane RMSE median {np.median(rmse):.2f} mm")
    if args.work.exists():
        shutil.rmtree(args.work)
    if args.masks_picture:
        from sfm_labels.masks import contact_sheet

        contact_sheet(args.masks_picture, list(seq.images), list(masks), [f"{n}" for n in seq.names])
    focal = f"{castel.K_COLOR[0, 0]:.4f}"
    for run in args.runs.split(","):
        inp = args.work / f"in_{run}"
        run_masks = masks
        if run == "grabcut":
            from sfm_labels.masks import propagate

            t = time.perf_counter()
            run_masks = np.stack(propagate(list(seq.images), tuple(int(v) for v in args.box.split(","))))
            iou = [(a & b).sum() / (a | b).sum() for a, b in zip(run_masks, masks, strict=True)]
            print(f"grabcut masks: IoU with the depth masks median {np.median(iou):.2f} (min {min(iou):.2f}), "
                  f"{time.perf_counter() - t:.0f} s")
            result["grabcut_iou"] = {"median": float(np.median(iou)), "min": float(min(iou))}
        img_dir, mask_dir = castel.write_inputs(seq, inp, run_masks, blackout=(run == "blackout"))
        out, report = args.work / f"out_{run}", args.work / f"report_{run}.json"
        cmd = ["build", "--images", str(img_dir), "--out", str(out), "--focal", focal,
               "--threads", str(args.threads), "--report", str(report), "--category", "castle"]
        if run in ("masks", "grabcut"):
            cmd += ["--masks", str(mask_dir)]
        t = time.perf_counter()
        rc = cli.main(cmd)
        entry = {"exit": rc, "seconds": round(time.perf_counter() - t, 1)}
        rep = json.loads(report.read_text()) if report.exists() else {}
        entry["reasons"] = rep.get("reasons", [])
        entry["motion_groups"] = rep.get("matching", {}).get("motion_groups")
        if rc == 0:
            err = castel.rotation_errors_deg(castel.dataset_poses(out), ref, seq.names)
            entry.update(registered=rep["reconstruction"]["registered"],
                         rotation_error_deg={"median": float(np.median(err)), "mean": float(err.mean()),
                                             "max": float(err.max())},
                         reprojection_px=rep["reconstruction"]["mean_reprojection_error_px"])
            print(f"{run}: accepted, {entry['registered']}/{len(frames)} registered, rotation error vs reference "
                  f"median {np.median(err):.2f} deg, mean {err.mean():.2f}, max {err.max():.2f} ({entry['seconds']} s)")
            if run == "masks" and args.picture:
                args.picture.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(out / "trajectory.png", args.picture)
        else:
            print(f"{run}: exit {rc}: {'; '.join(entry['reasons'])} ({entry['seconds']} s)")
        result["runs"][run] = entry
    result["load"] = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
