"""CPU benchmark: unsupervised KeypointNet vs the supervised baseline on procedural cars.

Renders a training set and a held-out set of procedural cars (different seeds, so
different instances), trains the small configuration three ways with the same
steps, batch and data, evaluates each with ``kpn eval`` and prints a table like the
paper's Table 1:

    a  supervised (L2 to the renderer's landmarks), no O-Net
    b  supervised, with the orientation flag of a pretrained (frozen) O-Net
    d  unsupervised, O-Net trained jointly (the paper's method)
    e  as d with the pose loss weighted 1.0 instead of 0.2 (not run by default)

Row b's O-Net is the one trained jointly in run d (the paper pretrains one the same
way), so d runs first. Every step is a ``kpn`` command, printed before it runs, so
the figures in docs/results.md can be reproduced by hand. Finished steps are
skipped on a rerun (datasets, runs and reports are kept under --work).

    python benchmarks/train_cpu.py --work bench --steps 3000
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

ROWS = {
    "a": "supervised",
    "b": "supervised + O-Net",
    "d": "ours (joint O-Net)",
    "e": "ours, pose weight 1.0",
}


def kpn(*args: str, env: dict | None = None) -> None:
    """Run one ``kpn`` command (printed first), failing loudly."""
    cmd = [sys.executable, "-m", "kpn_core.cli", *args]
    print("$ kpn " + " ".join(shlex.quote(a) for a in args), flush=True)
    subprocess.run(cmd, check=True, env={**os.environ, **(env or {})})


def render(work: Path, args: argparse.Namespace) -> tuple[Path, Path]:
    train_dir, test_dir = work / "cars_train", work / "cars_test"
    common = ["--category", "car", "--size", str(args.size), "--backgrounds", args.backgrounds]
    egl = {"PYOPENGL_PLATFORM": "egl"}
    if not train_dir.exists():
        kpn("render", "--out", str(train_dir), "--models", str(args.train_models), "--pairs-per-model", str(args.pairs),
            "--seed", "1", *common, env=egl)
    if not test_dir.exists():
        kpn(
            "render",
            "--out",
            str(test_dir),
            "--models",
            str(args.test_models),
            "--pairs-per-model",
            str(args.test_pairs),
            "--seed",
            "1001",
            *common,
            env=egl,
        )
    return train_dir, test_dir


def train_and_eval(row: str, work: Path, train_dir: Path, test_dir: Path, args: argparse.Namespace) -> dict:
    run, report = work / f"run_{row}", work / f"report_{row}"
    flags = [
        "--preset",
        "small",
        "--size",
        str(args.size),
        "--steps",
        str(args.steps),
        "--batch",
        str(args.batch),
        "--keypoints",
        str(args.keypoints),
        "--workers",
        str(args.workers),
        "--device",
        "cpu",
        "--val-every",
        str(args.val_every),
        "--val-pairs",
        str(args.val_pairs),
    ]
    run_flags = [] if args.threads is None else ["--threads", str(args.threads)]
    if args.channels is not None:
        flags += ["--channels", str(args.channels), "--onet-channels", str(args.channels // 2)]
    if row == "a":
        flags += ["--supervised", "--onet-mode", "none"]
    elif row == "e":
        flags += ["--loss-pose", "1.0"]
    elif row == "b":
        flags += [
            "--supervised",
            "--onet-mode",
            "pretrained",
            "--onet-checkpoint",
            str(work / "run_d" / "model.safetensors"),
        ]
    if not (run / "model.safetensors").exists():
        kpn("train", "--data", str(train_dir), "--val", str(test_dir), "--out", str(run), *flags, *run_flags)
    elif json.loads((run / "config.json").read_text())["steps"] > _step(run):
        kpn("train", "--data", str(train_dir), "--val", str(test_dir), "--out", str(run), "--resume", *run_flags)
    if not (report / "metrics.json").exists():
        kpn(
            "eval",
            "--ckpt",
            str(run),
            "--data",
            str(test_dir),
            "--out",
            str(report),
            "--no-progress",
            "--workers",
            str(args.workers),
        )
    return json.loads((report / "metrics.json").read_text())


def _step(run: Path) -> int:
    from kpn_core.checkpoint import read_header

    return int(read_header(run)[1]["step"])


def table(results: dict[str, dict]) -> str:
    lines = [
        "| row | method | pairs | mean (deg) | median (deg) | 3D-SE | O-Net accuracy |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row, m in results.items():
        rot = m["rotation_error_deg"]
        acc = m.get("orientation_accuracy")
        se = m.get("3d_se")
        lines.append(
            f"| {row} | {ROWS[row]} | {m['pairs']} | {rot['mean']:.2f} | {rot['median']:.2f} | "
            f"{'-' if se is None else f'{se:.3f}'} | {'-' if acc is None else f'{100 * acc:.1f}%'} |"
        )
    return "\n".join(lines)


def plot_curves(work: Path, rows: str, out_png: Path) -> Path:
    """Training loss and held-out median rotation error per step, one line per row."""
    import csv

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_loss, ax_val) = plt.subplots(1, 2, figsize=(10, 3.6))
    for row in rows:
        log_path = work / f"run_{row}" / "log.csv"
        if not log_path.is_file():
            continue
        logged = list(csv.DictReader(log_path.open()))
        train_rows = [r for r in logged if r["loss"]]
        val_rows = [r for r in logged if r["val_median_deg"]]
        ax_loss.plot(
            [int(r["step"]) for r in train_rows], [float(r["loss"]) for r in train_rows], label=f"{row}: {ROWS[row]}"
        )
        ax_val.plot(
            [int(r["step"]) for r in val_rows],
            [float(r["val_median_deg"]) for r in val_rows],
            "o-",
            label=f"{row}: {ROWS[row]}",
        )
    ax_loss.set(xlabel="step", ylabel="training loss (own objective)", yscale="log", title="training loss")
    ax_val.set(xlabel="step", ylabel="median rotation error (deg)", title="held-out validation", ylim=(0, None))
    for ax in (ax_loss, ax_val):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", type=Path, default=Path("bench_train_cpu"), help="datasets, runs and reports")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--size", type=int, default=64)
    p.add_argument(
        "--channels", type=int, default=None, help="backbone width (O-Net: half); default: the small preset's 32"
    )
    p.add_argument("--val-every", type=int, default=250)
    p.add_argument("--val-pairs", type=int, default=100)
    p.add_argument(
        "--keypoints", type=int, default=12, help="the procedural car has 12 landmarks; every row uses the same N"
    )
    p.add_argument("--train-models", type=int, default=200)
    p.add_argument("--pairs", type=int, default=20, help="pairs per training model")
    p.add_argument("--test-models", type=int, default=20)
    p.add_argument("--test-pairs", type=int, default=10, help="pairs per held-out model")
    p.add_argument("--backgrounds", default="none", help="none (black, as the paper's data) or builtin photos")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--threads", type=int, default=None, help="CPU threads per training process (1 on a busy machine)")
    p.add_argument("--rows", default="dab", help="which rows to run, in order (b needs d)")
    p.add_argument("--plot", type=Path, default=None, help="also write the loss/validation curves to this PNG")
    args = p.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    if args.threads is not None:  # also for kpn render / kpn eval, which read it at start-up
        os.environ["OMP_NUM_THREADS"] = str(args.threads)
    t0 = time.perf_counter()
    train_dir, test_dir = render(args.work, args)
    results = {}
    for row in args.rows:
        results[row] = train_and_eval(row, args.work, train_dir, test_dir, args)
    ordered = {r: results[r] for r in sorted(results)}
    text = table(ordered)
    (args.work / "table.md").write_text(text + "\n")
    print(text)
    if args.plot is not None:
        print(f"curves: {plot_curves(args.work, args.rows, args.plot)}")
    print(f"total wall time {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
