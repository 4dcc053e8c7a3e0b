"""The ``kpn eval`` report: metrics.json, pairs.csv and its pictures (histogram, keypoint grid)."""

from __future__ import annotations

import csv
import io
import math
import os
from pathlib import Path

import numpy as np

from .data import load_view
from .eval import EvalResult
from .files import json_text, paths_overlap, refuse_other_files, write_bytes, write_text

REPORT_FILES = {"metrics": "metrics.json", "pairs": "pairs.csv", "histogram": "errors_hist.png",
                "grid": "keypoints_grid.png"}  # what write_report writes, by its key


def check_report_dir(out: str | os.PathLike, data: str | os.PathLike, force: bool = False) -> None:
    """Refuse a report folder that would mix with, or write over, anything but an earlier report.

    ``out`` must be new, empty, or hold only report files (replaced only with ``force``), and must
    not be, contain or lie inside the dataset ``data`` (inputs are only read).

    Raises:
        FileExistsError: naming the folder and what is in the way.
    """
    out = Path(out)
    if paths_overlap(out, data):
        raise FileExistsError(f"{out} overlaps the dataset {data}: inputs are only read; write the report elsewhere")
    if not os.path.lexists(out):
        return
    if not out.is_dir():
        raise FileExistsError(f"{out}: exists and is not a folder")
    names = refuse_other_files(out, REPORT_FILES.values(), "a report folder must be new, empty or an earlier report")
    if names and not force:
        raise FileExistsError(f"{out / names[0]} already exists (pass --force to overwrite the earlier report)")


def write_report(result: EvalResult, out_dir: str | os.PathLike, grid: int = 32) -> dict[str, Path]:
    """Write metrics.json, pairs.csv, errors_hist.png and keypoints_grid.png (atomically).

    Args:
        result: from :func:`evaluate` or :func:`evaluate_predictions`.
        out_dir: report directory (created).
        grid: number of views in the keypoint grid (0: no grid).
    Returns:
        {"metrics": path, "pairs": path, "histogram": path, "grid": path (if drawn)}.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {key: out / REPORT_FILES[key] for key in ("metrics", "pairs", "histogram")}
    write_text(paths["metrics"], json_text(result.metrics))  # strict JSON: an undefined figure is null
    write_text(paths["pairs"], _pairs_csv(result))
    title = f"{result.metrics['pairs']} pairs of {Path(result.dataset.root).name}"
    png = error_histogram_png(result.errors_deg, title)
    write_bytes(paths["histogram"], png)
    if grid > 0:
        from .viz import save_png

        paths["grid"] = save_png(out / REPORT_FILES["grid"], keypoint_grid(result, grid))
    return paths


def _pairs_csv(result: EvalResult) -> str:
    idx = result.predictions.index()
    flags = result.predictions.flag
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["a", "b", "object", "rotation_error_deg", "flag_a", "flag_b", "true_flag_a", "true_flag_b"])
    for (a, b), e in zip(result.pairs, result.errors_deg, strict=True):
        tf = ("", "") if result.true_flags is None else (result.true_flags[idx[a]], result.true_flags[idx[b]])
        w.writerow([a, b, result.dataset.views[a].object, f"{e:.4f}", flags[idx[a]], flags[idx[b]], *tf])
    return buf.getvalue()


def error_histogram_png(errors_deg: np.ndarray, title: str = "", log_count: bool = True, bin_deg: float = 2.0) -> bytes:
    """The paper's Figure 2: histogram of angular errors over 0-180 degrees, as PNG bytes.

    Mean and median are drawn as vertical lines; a log count axis keeps the
    180-degree flips (wrong orientation flags) visible next to the main mode.
    """
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    e = np.asarray(errors_deg, dtype=np.float64)
    fig = Figure(figsize=(6.4, 3.6), dpi=120)
    ax = fig.subplots()
    ax.hist(e, bins=np.arange(0.0, 180.0 + bin_deg, bin_deg), color="#4c72b0", edgecolor="white", linewidth=0.3)
    mean, median = float(e.mean()), float(np.median(e))
    ax.axvline(mean, color="#c44e52", linestyle="-", linewidth=1.2, label=f"mean {mean:.2f}°")
    ax.axvline(median, color="#55a868", linestyle="--", linewidth=1.2, label=f"median {median:.2f}°")
    ax.set_xlim(0, 180)
    ax.set_xticks(range(0, 181, 30))
    if log_count:
        from matplotlib.ticker import FuncFormatter, NullFormatter

        ax.set_yscale("log")
        ax.set_ylim(bottom=0.7)  # a single pair still shows as a bar
        ax.yaxis.set_major_formatter(FuncFormatter(lambda y, _: f"{y:g}"))  # counts, not 10^k
        ax.yaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("rotation error (degrees)")
    ax.set_ylabel("pairs" + (" (log)" if log_count else ""))
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8, frameon=False)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def keypoint_grid(result: EvalResult, count: int = 32, min_side: int = 128, columns: int = 8) -> np.ndarray:
    """Views with their predicted keypoints, colour = keypoint index, as one RGB picture.

    Views are spread evenly over the evaluated ones (so several objects appear).
    Small images are enlarged (nearest) to ``min_side`` so the dots stay readable.
    A view whose flag differs from the true flag gets a red frame.

    Returns:
        (H, W, 3) uint8.
    """
    import cv2

    from .viz import contact_sheet, draw_points

    preds = result.predictions
    V = len(preds.view_ids)
    picks = np.unique(np.linspace(0, V - 1, min(count, V)).round().astype(int))
    tiles = []
    for i in picks:
        img = load_view(result.dataset.views[preds.view_ids[i]], result.size)["image"].permute(1, 2, 0).numpy() * 255
        img = img.round().astype(np.uint8)
        k = max(1, math.ceil(min_side / min(img.shape[:2])))
        if k > 1:
            img = cv2.resize(img, None, fx=k, fy=k, interpolation=cv2.INTER_NEAREST)
        tile = draw_points(img, (preds.uv[i] + 0.5) * k - 0.5)
        if result.true_flags is not None and preds.flag[i] != result.true_flags[i]:
            cv2.rectangle(tile, (0, 0), (tile.shape[1] - 1, tile.shape[0] - 1), (255, 0, 0), 2)
        tiles.append(tile)
    return contact_sheet(tiles, columns=columns)
