"""The paper's Table 1 rows on one CPU budget: supervised vs ours, with and without a pretrained O-Net.

On the learning test's data (40 procedural cars x 16 pairs, 20 held-out cars x 10 pairs,
32 px, black background; ``--backgrounds POOL`` composites held-out photos behind the
test views and random training photos behind the training views), the learning test's
network (small preset at 16 channels, O-Net 8) with 12 keypoints (the car's 12 landmarks,
so that the supervised rows predict as many), ``--steps`` steps of 8 pairs per row:

* ``onet``: ``kpn train --onet-only`` (the orientation network alone), the frozen O-Net
  of rows b and c; its CPU time is added to theirs;
* a ``supervised``: L2 to the landmarks, no O-Net;
* b ``supervised_onet``: the same with the frozen O-Net's flag;
* c ``ours_pretrained``: the paper's losses and weights (with the ``small`` preset's 128
  pose-noise draws) against the frozen O-Net;
* d ``ours_joint``: the same with the O-Net trained alongside (its flag used once it is
  right 95% of the time).

Each row is evaluated by ``kpn eval`` on the 200 held-out pairs; the table prints mean,
median, share over 90 deg, 3D-SE, O-Net accuracy and the CPU seconds of its training
processes (user + system; comparable between rows whatever else the machine runs).

    python benchmarks/table1.py --seeds 0 --work bench_table1
    python benchmarks/table1.py --seeds 0 --work bench_table1_photos --backgrounds pool
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from pose_draws import ensure_data  # noqa: E402  (the learning test's datasets)

NETWORK = ["--preset", "small", "--size", "32", "--channels", "16", "--onet-channels", "8", "--keypoints", "12"]
ROWS = {  # row -> (label, extra train arguments, uses the frozen O-Net)
    "supervised": ("a supervised, no O-Net", ["--supervised", "--onet-mode", "none"], False),
    "supervised_onet": ("b supervised + frozen O-Net", ["--supervised", "--onet-mode", "pretrained"], True),
    "ours_pretrained": ("c ours + frozen O-Net", ["--onet-mode", "pretrained"], True),
    "ours_joint": ("d ours, joint O-Net", ["--onet-mode", "joint"], False),
}


def kpn(*args: str) -> float:
    """Run ``kpn ARGS``; returns the CPU seconds (user + system) it used."""
    print("$ kpn " + " ".join(args), flush=True)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run([sys.executable, "-m", "kpn_core.cli", *args], check=True)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def composite(test_dir: Path, pool: Path, out: Path) -> Path:
    """The held-out pairs re-rendered over held-out photos (same cars and cameras, seed 1001)."""
    if not out.exists():
        kpn("render", "--out", str(out), "--models", "20", "--pairs-per-model", "10", "--seed", "1001",
            "--category", "car", "--size", "32", "--backgrounds", str(pool / "heldout"))
    return out


def train_row(run: Path, train_dir: Path, test_dir: Path, extra: list[str], steps: int, seed: int, augment: list[str]):
    """Train one row (skipped when its model exists); returns the CPU seconds spent now (0 if skipped)."""
    if (run / "model.safetensors").exists():
        return json.loads((run / "cpu_seconds.json").read_text())["cpu_seconds"]
    if (run / "config.json").exists():  # an interrupted row: its checkpoint goes on
        cpu = kpn("train", "--data", str(train_dir), "--val", str(test_dir), "--out", str(run), "--resume",
                  "--threads", "1", "--no-progress")
    else:
        cpu = kpn("train", "--data", str(train_dir), "--val", str(test_dir), "--out", str(run), *NETWORK, *extra,
                  *augment, "--steps", str(steps), "--val-every", str(steps), "--val-pairs", "200", "--workers", "0",
                  "--threads", "1", "--seed", str(seed), "--no-progress")
    (run / "cpu_seconds.json").write_text(json.dumps({"cpu_seconds": cpu}))
    return cpu


def evaluate(run: Path, test_dir: Path) -> dict:
    report = run / "eval"
    kpn("eval", "--ckpt", str(run), "--data", str(test_dir), "--out", str(report), "--grid", "0", "--workers", "0",
        "--no-progress", "--force")
    m = json.loads((report / "metrics.json").read_text())
    e = m["rotation_error_deg"]
    return {"mean": e["mean"], "median": e["median"], "over_90": e["over_90"], "3d_se": m["3d_se"],
            "onet_accuracy": m["orientation_accuracy"]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--steps", type=int, default=1000, help="steps of 8 pairs per row (the learning test's budget)")
    p.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
    p.add_argument("--backgrounds", type=Path, default=None,
                   help="a `kpn backgrounds fetch` pool: train/ photos behind training views, heldout/ behind tests")
    p.add_argument("--work", type=Path, default=Path("bench_table1"))
    args = p.parse_args(argv)
    train_dir, test_dir = ensure_data(args.work)
    augment = []
    if args.backgrounds:
        test_dir = composite(test_dir, args.backgrounds, args.work / "test_photos")
        augment = ["--augment-backgrounds", str(args.backgrounds / "train")]
    results: dict = {"load_average_1min": os.getloadavg()[0], "steps": args.steps, "rows": {}}
    for seed in args.seeds:
        onet_run = args.work / f"onet-s{seed}"
        onet_cpu = 0.0
        if any(ROWS[r][2] for r in args.rows):
            onet_cpu = train_row(onet_run, train_dir, test_dir, ["--onet-only"], args.steps, seed, augment)
            results["rows"][f"onet-s{seed}"] = {"cpu_seconds": onet_cpu, **evaluate(onet_run, test_dir)}
        for row in args.rows:
            label, extra, frozen = ROWS[row]
            if frozen:
                extra = [*extra, "--onet-checkpoint", str(onet_run / "model.safetensors")]
            run = args.work / f"{row}-s{seed}"
            cpu = train_row(run, train_dir, test_dir, extra, args.steps, seed, augment) + (onet_cpu if frozen else 0)
            results["rows"][f"{row}-s{seed}"] = {"label": label, "cpu_seconds": cpu, **evaluate(run, test_dir)}
            print(json.dumps({row: results["rows"][f"{row}-s{seed}"]}), flush=True)
    print(json.dumps(results, indent=2))
    print("\n| row | mean | median | over 90 | 3D-SE | O-Net acc | CPU s |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name, r in results["rows"].items():
        acc = f"{100 * r['onet_accuracy']:.1f}%" if r["onet_accuracy"] is not None else "-"
        print(f"| {r.get('label', name)} ({name}) | {r['mean']:.1f} | {r['median']:.1f} | {100 * r['over_90']:.1f}% "
              f"| {r['3d_se']:.3f} | {acc} | {r['cpu_seconds']:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
