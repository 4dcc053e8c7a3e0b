"""Held-out validation of training runs side by side, at the steps they share.

    .venv/bin/python benchmarks/compare_runs.py RUN_A RUN_B [RUN_C ...] [--every 1000]

Reads each run's ``log.csv`` (the rows ``kpn train`` writes at every ``--val-every``:
held-out median and mean rotation error, O-Net accuracy) and prints one markdown table:
a row per shared step that is a multiple of ``--every`` (and the last shared step), a
column per run, with the hours the run had been going at that step (its logged
``elapsed_s``: wall time, so pauses and other loads on the machine count). Used for
issue 14's supervised baseline against the shipped recipe (docs/models.md), which share
data, initialisation, augmentation and schedule.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path


def validation_rows(run: Path) -> dict[int, dict[str, float]]:
    """step -> {median, mean, onet, elapsed} from a run's log.csv (elapsed: of the nearest earlier row)."""
    out, elapsed = {}, 0.0
    with open(run / "log.csv") as f:
        for row in csv.DictReader(f):
            if row.get("elapsed_s"):
                elapsed = float(row["elapsed_s"])
            if row.get("val_median_deg"):
                out[int(row["step"])] = {
                    "median": float(row["val_median_deg"]),
                    "mean": float(row["val_mean_deg"]),
                    "onet": float(row["val_onet_accuracy"] or "nan"),
                    "elapsed": elapsed,
                }
    return out


def labels(runs: list[Path]) -> list[str]:
    """Each run's folder name, or its last two path parts where names repeat (repro/run, ship64/run)."""
    names = [run.name for run in runs]
    return [f"{run.resolve().parent.name}/{run.name}" if names.count(run.name) > 1 else run.name for run in runs]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="run folders (each with a log.csv)")
    p.add_argument("--every", type=int, default=1000, help="show the shared steps that are multiples of this")
    args = p.parse_args(argv)
    for run in args.runs:
        if not (run / "log.csv").is_file():
            p.error(f"{run}: no log.csv (is it a kpn train run folder?)")
    tables = [validation_rows(run) for run in args.runs]
    shared = sorted(set.intersection(*(set(t) for t in tables)))
    if not shared:
        p.error("the runs share no validation step")
    steps = [s for s in shared if s % args.every == 0] + ([shared[-1]] if shared[-1] % args.every else [])
    print("| step | " + " | ".join(f"{name}: median / mean / O-Net (hours)" for name in labels(args.runs)) + " |")
    print("| --- |" + " --- |" * len(args.runs))
    for step in steps:
        cells = [
            f"{t[step]['median']:.1f} / {t[step]['mean']:.1f} / {t[step]['onet']:.0%} ({t[step]['elapsed'] / 3600:.2f})"
            for t in tables
        ]
        print(f"| {step} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
