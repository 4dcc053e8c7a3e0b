"""Evaluation as in the paper (Sec. 6, Table 1, Figure 2): pose from keypoints, 3D-SE.

For every test pair (a, b) the keypoints of both views are predicted with the
inference function (the O-Net's flag, no pose noise), lifted to 3D with each
view's intrinsics, and aligned by Procrustes; the error is the geodesic angle
between the estimated rotation and the true one of ``T_b_a``.

**3D-SE** (paper Sec. 6, "Keypoint location consistency"). Each view's 3D keypoints
are mapped to the object frame with the view's known ``cam_from_world``. For object
o and keypoint i, with the object-frame positions ``x_v`` over the object's kept views
v = 1..n (n >= 2) and their mean ``m``::

    s_oi = sqrt( sum_v ||x_v - m||^2 / (n - 1) )      (3D sample standard deviation)
    3D-SE = mean over objects o and keypoints i of s_oi

in object units (the canonical object's longest side is 2). A view is kept when it
belongs to at least one evaluated pair whose rotation error is below 90 degrees (the
paper drops orientation failures this way); objects with fewer than two kept views
do not count. The paper calls this a "standard error"; its figures (about 0.2 for a
car of length 2) are a spread of locations, not a standard error of a mean, which is
what is computed here. Degenerate keypoints score well on it (all keypoints at
the image centre map to nearly one object point), so it means something only next
to a low rotation error.

Every step is a small function on arrays, so the same metric path scores any source
of keypoints: :func:`landmark_predictions` feeds the ground-truth landmarks through it
(rotation error and 3D-SE near 0), which is how the metric code is tested.
"""
from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader
from torch.utils.data import Dataset as TorchDataset
from tqdm import tqdm

from .config import to_dict
from .data import load_view
from .dataset import Dataset, load_dataset
from .fast import InferenceFn, compile_for_inference
from .files import write_bytes, write_text
from .geometry import (
    invert_rigid,
    orientation_flag,
    procrustes,
    project,
    relative_pose,
    rotation_distance,
    scale_intrinsics,
    transform_points,
    unproject,
)
from .model import KeypointNet

log = logging.getLogger(__name__)

ACCURACY_THRESHOLDS_DEG = (5.0, 15.0, 30.0)
AUC_THRESHOLDS_DEG = (5.0, 10.0, 30.0)
OUTLIER_DEG = 90.0  # the paper's cut for 3D-SE: larger errors are orientation failures


# ----------------------------------------------------------------------------- keypoints per view


@dataclass
class ViewPredictions:
    """Keypoints of a list of views, in the pixels of the images the network saw.

    Attributes:
        view_ids: V view ids.
        uv: (V, N, 2) float64 pixels.
        z: (V, N) float64 camera depth.
        flag: (V,) int orientation flags given to the keypoint network.
        K: (V, 3, 3) float64 intrinsics of those images.
    """

    view_ids: list[str]
    uv: np.ndarray
    z: np.ndarray
    flag: np.ndarray
    K: np.ndarray

    def points_cam(self) -> np.ndarray:
        """(V, N, 3) camera-frame keypoints."""
        return unproject(torch.from_numpy(self.uv), torch.from_numpy(self.z), torch.from_numpy(self.K)).numpy()

    def index(self) -> dict[str, int]:
        return {v: i for i, v in enumerate(self.view_ids)}


def _view_K(dataset: Dataset, view_id: str, size: int | None) -> np.ndarray:
    """Intrinsics of a view after load_view's resize to size x size (without reading the image)."""
    view = dataset.views[view_id]
    K = torch.from_numpy(view.K)
    if size is not None:
        h, w = dataset.image_size
        if (h, w) != (size, size):
            K = scale_intrinsics(K, size / w, size / h)
    return K.numpy()


class _Views(TorchDataset):
    """Views of a dataset as network inputs: (3, S, S) image and (3, 3) K per item."""

    def __init__(self, dataset: Dataset, view_ids: Sequence[str], size: int | None):
        self.dataset, self.view_ids, self.size = dataset, list(view_ids), size

    def __len__(self) -> int:
        return len(self.view_ids)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        v = load_view(self.dataset.views[self.view_ids[i]], self.size)
        return v["image"], v["K"].double()


def predict_views(
    fn: InferenceFn,
    dataset: Dataset,
    view_ids: Sequence[str],
    size: int,
    batch_size: int = 32,
    progress: bool = True,
    workers: int = 0,
) -> ViewPredictions:
    """Run the inference function over views, ``batch_size`` at a time.

    Images are loaded with :func:`kpn_core.data.load_view` at ``size`` (as in
    training), by ``workers`` background processes when > 0.
    """
    uv, z, flag, K = [], [], [], []
    loader = DataLoader(_Views(dataset, view_ids, size), batch_size=batch_size, shuffle=False, num_workers=workers)
    with tqdm(total=len(loader.dataset), desc="eval", unit="view", disable=not progress, leave=False) as bar:
        for images, Ks in loader:
            out = fn(images)
            uv.append(out["uv"].detach().cpu().double().numpy())
            z.append(out["z"].detach().cpu().double().numpy())
            flag.append(out["flag"].detach().cpu().numpy().round().astype(int))
            K.append(Ks.numpy())
            bar.update(len(images))
    arrays = (np.concatenate(x) for x in (uv, z, flag, K))
    return ViewPredictions(list(view_ids), *arrays)


def landmark_predictions(dataset: Dataset, view_ids: Sequence[str], size: int | None = None) -> ViewPredictions:
    """Ground-truth "keypoints": each view's landmarks projected with its camera.

    The oracle for the metric path (errors near zero) and an upper bound for a model.
    Flags are the true orientation flags.

    Raises:
        ValueError: if a view has no landmarks.
    """
    uv, z, flag, K = [], [], [], []
    for vid in view_ids:
        view = dataset.views[vid]
        if view.landmarks is None:
            raise ValueError(f"view {vid!r} of {dataset.root} has no landmarks")
        Kv = torch.from_numpy(_view_K(dataset, vid, size))
        T = torch.from_numpy(view.cam_from_world)
        pts = transform_points(T, torch.from_numpy(view.landmarks))
        uv.append(project(pts, Kv).numpy())
        z.append(pts[:, 2].numpy())
        flag.append(int(orientation_flag(T, Kv)))
        K.append(Kv.numpy())
    return ViewPredictions(list(view_ids), np.stack(uv), np.stack(z), np.array(flag), np.stack(K))


# ----------------------------------------------------------------------------- metrics on arrays


def pair_rotation_errors_deg(points_a: np.ndarray, points_b: np.ndarray, T_b_a: np.ndarray) -> np.ndarray:
    """Angle between the Procrustes rotation of each keypoint pair and the true one.

    Args:
        points_a, points_b: (P, N, 3) camera-frame keypoints of views a and b.
        T_b_a: (P, 4, 4) true transforms from camera a to camera b.
    Returns:
        (P,) degrees in [0, 180].
    """
    T_hat = procrustes(torch.as_tensor(points_a, dtype=torch.float64), torch.as_tensor(points_b, dtype=torch.float64))
    R = torch.as_tensor(T_b_a, dtype=torch.float64)[..., :3, :3]
    return np.degrees(rotation_distance(T_hat[..., :3, :3], R).numpy())


def rotation_error_summary(errors_deg: np.ndarray) -> dict[str, float]:
    """Statistics of rotation errors (degrees).

    ``acc_T``: fraction of pairs with error < T. ``auc_T``: area under the accuracy
    curve from 0 to T, normalised to [0, 1]; exactly ``mean(max(0, 1 - e / T))``.
    ``over_90``: fraction of orientation failures (error >= 90).
    """
    e = np.asarray(errors_deg, dtype=np.float64)
    if e.size == 0:
        raise ValueError("no rotation errors to summarise (no pairs evaluated)")
    out = {
        "mean": float(e.mean()),
        "median": float(np.median(e)),
        "p25": float(np.percentile(e, 25)),
        "p75": float(np.percentile(e, 75)),
        "p90": float(np.percentile(e, 90)),
        "max": float(e.max()),
    }
    out.update({f"acc_{t:g}": float((e < t).mean()) for t in ACCURACY_THRESHOLDS_DEG})
    out.update({f"auc_{t:g}": float(np.clip(1.0 - e / t, 0.0, 1.0).mean()) for t in AUC_THRESHOLDS_DEG})
    out["over_90"] = float((e >= OUTLIER_DEG).mean())
    return out


def object_frame_points(points_cam: np.ndarray, cam_from_world: np.ndarray) -> np.ndarray:
    """Map camera-frame keypoints to the object (world) frame.

    Args:
        points_cam: (V, N, 3).
        cam_from_world: (V, 4, 4).
    Returns:
        (V, N, 3).
    """
    T = invert_rigid(torch.as_tensor(cam_from_world, dtype=torch.float64))
    return transform_points(T, torch.as_tensor(points_cam, dtype=torch.float64)).numpy()


def keypoint_spread_3d(points_obj: np.ndarray, objects: Sequence[str]) -> dict[str, Any]:
    """3D-SE: spread of each keypoint's object-frame position over the views of an object.

    See the module docstring for the definition.

    Args:
        points_obj: (V, N, 3) object-frame keypoints of the kept views.
        objects: V object ids.
    Returns:
        ``3d_se`` (float, None when no object has two views), ``per_keypoint`` (N,)
        list of the mean spread per keypoint index, ``objects`` and ``views`` counted.
    """
    pts = np.asarray(points_obj, dtype=np.float64)
    labels = np.asarray(list(objects))
    spreads, views = [], 0
    for o in dict.fromkeys(labels.tolist()):
        x = pts[labels == o]  # (n, N, 3)
        if len(x) < 2:
            continue
        views += len(x)
        d2 = ((x - x.mean(axis=0)) ** 2).sum(axis=-1).sum(axis=0)  # (N,)
        spreads.append(np.sqrt(d2 / (len(x) - 1)))
    if not spreads:
        return {"3d_se": None, "per_keypoint": None, "objects": 0, "views": 0}
    s = np.stack(spreads)  # (objects, N)
    return {"3d_se": float(s.mean()), "per_keypoint": s.mean(axis=0).tolist(), "objects": len(s), "views": views}


# ----------------------------------------------------------------------------- evaluation


@dataclass
class EvalResult:
    """What :func:`evaluate` measured.

    Attributes:
        metrics: the metrics.json dict.
        pairs: P (a, b) view ids evaluated.
        errors_deg: (P,) rotation errors.
        predictions: keypoints of every view of those pairs.
        true_flags: (V,) true orientation flags, or None when the dataset's world
            frame is not the canonical object frame.
        dataset: the dataset (for pictures).
        size: image size the network saw (None: stored size).
    """

    metrics: dict[str, Any]
    pairs: list[tuple[str, str]]
    errors_deg: np.ndarray
    predictions: ViewPredictions
    true_flags: np.ndarray | None
    dataset: Dataset
    size: int | None = None


def _as_dataset(data: Dataset | str | os.PathLike) -> Dataset:
    return data if isinstance(data, Dataset) else load_dataset(data)


def _pairs_of(dataset: Dataset, max_pairs: int | None) -> list[tuple[str, str]]:
    pairs = list(dataset.pairs)
    if not pairs:
        raise ValueError(f"{dataset.root}: the dataset has no pairs to evaluate")
    return pairs if max_pairs is None else pairs[: int(max_pairs)]


def evaluate_predictions(
    dataset: Dataset,
    preds: ViewPredictions,
    pairs: Sequence[tuple[str, str]] | None = None,
    has_onet: bool = True,
    size: int | None = None,
) -> EvalResult:
    """Score view keypoints on a dataset's pairs: rotation errors, orientation, 3D-SE.

    Args:
        dataset: the test set.
        preds: keypoints of (at least) every view of ``pairs``.
        pairs: (a, b) view ids; default all of the dataset's.
        has_onet: whether the flags came from an orientation network (else no
            orientation accuracy is reported).
        size: the image size the predictions were made at (for the pictures).
    """
    pairs = list(dataset.pairs if pairs is None else pairs)
    if not pairs:
        raise ValueError(f"{dataset.root}: no pairs to evaluate")
    idx = preds.index()
    missing = [v for p in pairs for v in p if v not in idx]
    if missing:
        raise ValueError(f"no keypoints given for view {missing[0]!r} (and {len(missing) - 1} more) of the pairs")
    ia = np.array([idx[a] for a, _ in pairs])
    ib = np.array([idx[b] for _, b in pairs])
    pts = preds.points_cam()  # (V, N, 3)
    cfw = np.stack([dataset.views[v].cam_from_world for v in preds.view_ids])  # (V, 4, 4)
    T_b_a = relative_pose(torch.from_numpy(cfw[ia]), torch.from_numpy(cfw[ib])).numpy()
    errors = pair_rotation_errors_deg(pts[ia], pts[ib], T_b_a)

    kept = np.zeros(len(preds.view_ids), bool)
    good = errors < OUTLIER_DEG
    kept[ia[good]] = True
    kept[ib[good]] = True
    objects = [dataset.views[v].object for v in preds.view_ids]
    kept_objects = [o for o, k in zip(objects, kept, strict=True) if k]
    spread = keypoint_spread_3d(object_frame_points(pts[kept], cfw[kept]), kept_objects)

    canonical = dataset.canonical_frame
    true_flags = None
    if canonical:
        true_flags = np.array(
            [int(orientation_flag(torch.from_numpy(cfw[i]), torch.from_numpy(preds.K[i]))) for i in range(len(cfw))]
        )
    orient = float((preds.flag == true_flags).mean()) if canonical and has_onet else None

    metrics: dict[str, Any] = {
        "pairs": len(pairs),
        "views": len(preds.view_ids),
        "objects": len(set(objects)),
        "keypoints": int(preds.uv.shape[1]),
        "rotation_error_deg": rotation_error_summary(errors),
        "orientation_accuracy": orient,
        "3d_se": spread["3d_se"],
        "3d_se_detail": {
            "per_keypoint": spread["per_keypoint"],
            "objects": spread["objects"],
            "views": spread["views"],
            "definition": "mean over objects and keypoints of sqrt(sum_v ||x_v - mean||^2 / (n - 1)), object-frame "
            "keypoints of the views in a pair with rotation error < 90 deg; object units (longest side 2)",
        },
        "data": {"root": str(dataset.root), "source": dataset.meta["source"], "category": dataset.meta.get("category")},
    }
    return EvalResult(metrics, pairs, errors, preds, true_flags, dataset, size)


def evaluate(
    model: KeypointNet,
    data: Dataset | str | os.PathLike,
    device: str | torch.device = "cpu",
    batch_size: int = 32,
    precision: str = "fp32",
    info: dict | None = None,
    max_pairs: int | None = None,
    progress: bool = True,
    workers: int = 2,
) -> EvalResult:
    """Evaluate a model on a dataset's pairs, as ``kpn eval`` does.

    Uses :func:`kpn_core.fast.compile_for_inference` (the path of ``kpn predict``),
    so the flag comes from the O-Net and there is no pose noise. Each view is
    predicted once even when it is in several pairs.

    Args:
        model: the network.
        data: a dataset directory or a loaded Dataset (pairs.jsonl defines the pairs).
        info: checkpoint facts to record under ``metrics["model"]``.
        max_pairs: evaluate only the first pairs (quick looks).
        workers: image-loading processes (0: load in this process).
    Returns:
        an :class:`EvalResult`; ``result.metrics`` is the metrics.json dict.
    """
    dataset = _as_dataset(data)
    pairs = _pairs_of(dataset, max_pairs)
    view_ids = list(dict.fromkeys(v for p in pairs for v in p))
    size = int(model.cfg.image_size)
    fn = compile_for_inference(model, device, precision)
    log.info("evaluating %d pairs (%d views) of %s on %s", len(pairs), len(view_ids), dataset.root, device)
    start = time.perf_counter()
    preds = predict_views(fn, dataset, view_ids, size, batch_size, progress, workers)
    seconds = time.perf_counter() - start
    result = evaluate_predictions(dataset, preds, pairs, has_onet=model.onet is not None, size=size)
    result.metrics["model"] = {"config": to_dict(model.cfg), "info": info or {}}
    result.metrics["inference"] = {
        "device": str(device),
        "precision": precision,
        "batch_size": batch_size,
        "seconds": seconds,  # image loading included
        "views_per_s": len(view_ids) / seconds if seconds > 0 else None,
    }
    return result


# ----------------------------------------------------------------------------- the report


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
    paths = {"metrics": out / "metrics.json", "pairs": out / "pairs.csv", "histogram": out / "errors_hist.png"}
    text = json.dumps(result.metrics, indent=2, allow_nan=False) + "\n"
    write_text(paths["metrics"], text)
    write_text(paths["pairs"], _pairs_csv(result))
    title = f"{result.metrics['pairs']} pairs of {Path(result.dataset.root).name}"
    png = error_histogram_png(result.errors_deg, title)
    write_bytes(paths["histogram"], png)
    if grid > 0:
        from .viz import save_png

        paths["grid"] = save_png(out / "keypoints_grid.png", keypoint_grid(result, grid))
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
