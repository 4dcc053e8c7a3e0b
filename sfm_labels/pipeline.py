"""The whole ``sfm-labels build``: stages chained, gates applied, labels written or refused.

:func:`build` returns the written dataset's path and its report, or raises

* :class:`~sfm_labels.images.InputError` (exit status 2): the input cannot be used,
* :class:`Refused` (exit status 3): a gate refused the sequence; carries the report,
* :class:`~sfm_labels.reconstruct.ReconstructionError` (exit status 4): COLMAP crashed
  or timed out.

The user's input is only read; ``out`` appears only when labels were written. What a
build takes, and its checks, is sfm_labels.build_config.
"""
from __future__ import annotations

import logging
import os
import re
import shutil
import tempfile
import time
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from kpn_core.config import DEFAULT_CAMERA_DISTANCE
from kpn_core.files import OutputLock

from . import export
from . import gates as G
from . import images as I
from . import normalize as N
from . import reconstruct as R
from . import views as V
from .build_config import BuildConfig
from .camera import radial_displacement

logger = logging.getLogger(__name__)

STAGES = ("read", "features", "matching", "mapping", "gates", "views")
SEQUENTIAL_MIN_FRAMES = 40  # shorter videos are matched exhaustively (closes loops for free)


class Refused(Exception):
    """The gates refused the sequence; ``report`` says why (exit status 3)."""

    def __init__(self, reasons: list[str], report: dict):
        super().__init__("; ".join(reasons))
        self.reasons = reasons
        self.report = report



class _Timer:
    """Seconds per stage, and a progress bar over the stages."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.started = time.perf_counter()  # start of the current stage
        self.bar = tqdm(total=len(STAGES), desc="sfm-labels", unit="stage", disable=None, leave=False)

    @contextmanager
    def stage(self, name: str):
        self.bar.set_description(f"sfm-labels: {name}")
        logger.info("%s ...", name)
        self.started = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = round(time.perf_counter() - self.started, 3)
            self.bar.update(1)

    def close(self) -> None:
        self.bar.close()


def _refuse_if_failed(gates: list[G.Gate], report: dict) -> None:
    report["gates"] = report.get("gates", []) + [g.to_dict() for g in gates]
    bad = G.failed(gates)
    if bad:
        raise Refused([g.reason for g in bad], report)


def build(cfg: BuildConfig) -> tuple[Path, dict]:
    """Run the pipeline; returns (dataset path, report). See the module docstring for errors."""
    cfg.validate()
    t_start = time.perf_counter()
    threads = cfg.threads or os.cpu_count() or 1
    pairs_mode = export.parse_pairs(str(cfg.pairs))
    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    lock = OutputLock(out, "sfm-labels output", suffix="sfm-lock")  # one build per --out at a time
    try:
        _remove_stale_work(out)
        if cfg.work:
            work = Path(cfg.work)
            if work.is_dir() and any(work.iterdir()) and not (work / WORK_MARKER).is_file():
                # its database.db, images/ and sparse/ would be replaced: a COLMAP project of the user's?
                raise I.InputError(
                    f"--work {work} holds other files; give a new or empty folder (or one sfm-labels made)"
                )
        else:  # next to --out, where a run killed outright leaves it for the next run to remove
            work = Path(tempfile.mkdtemp(prefix=f"{WORK_PREFIX}{out.name}.", dir=out.parent))
        work.mkdir(parents=True, exist_ok=True)
        (work / WORK_MARKER).write_text("an sfm-labels workspace: its files are replaced by the next run\n")
        return _build_in(cfg, work, threads, pairs_mode, t_start)
    finally:
        lock.release()


WORK_PREFIX = ".sfm-labels-work-"
WORK_MARKER = ".sfm-labels-workspace"  # marks a --work folder as ours (a later run may replace its files)


def _remove_stale_work(out: Path) -> None:
    """Workspaces a killed run for the same ``out`` left behind (the caller holds the lock).

    The temporary COLMAP workspace lives next to ``out`` as
    ``.sfm-labels-work-<out name>.XXXXXXXX``, so a run killed outright (SIGKILL,
    power loss) leaves it where the next run for that ``out`` finds and removes it.
    """
    pattern = re.compile(rf"^{re.escape(WORK_PREFIX)}{re.escape(out.name)}\.[a-z0-9_]{{8}}$")
    for p in out.parent.iterdir():
        if pattern.match(p.name) and p.is_dir() and not p.is_symlink():
            logger.info("removing the workspace of an interrupted run: %s", p)
            shutil.rmtree(p, ignore_errors=True)


def _build_in(cfg: BuildConfig, work: Path, threads: int, pairs_mode, t_start: float) -> tuple[Path, dict]:
    timer = _Timer()
    report: dict = {"status": "running", "options": _options(cfg, threads), "gates": []}
    keep_work = cfg.work is not None
    try:
        return _build(cfg, work, threads, pairs_mode, timer, report, t_start)
    except Refused as e:
        report.update(status="refused", reasons=e.reasons)
        raise
    except R.ReconstructionError:
        keep_work = True  # the logs (and the features computed so far) are what the user needs now
        logger.warning("kept COLMAP's workspace for inspection: %s%s", work,
                       "" if cfg.work else " (the next run for this --out removes it)")
        raise
    finally:
        report.setdefault("timings_s", dict(timer.seconds))
        report["timings_s"]["total"] = round(time.perf_counter() - t_start, 3)
        timer.close()
        if not keep_work:
            shutil.rmtree(work, ignore_errors=True)


def _options(cfg: BuildConfig, threads: int) -> dict:
    d = asdict(cfg)
    d["threads"] = threads
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in d.items()}


def _build(cfg, work, threads, pairs_mode, timer, report, t_start):
    staged_dir = work / "images"
    with timer.stage("read"):
        if cfg.video is not None:
            staged = I.stage_video(cfg.video, staged_dir, cfg.every, cfg.max_image_size,
                                   keep_dir=Path(cfg.images) if cfg.images else None, masks_dir=cfg.masks)
        else:
            staged = I.stage_images(cfg.images, staged_dir, cfg.max_image_size, cfg.masks)
    n_in = len(staged.images)
    report["input"] = {
        "images_in": n_in + len(staged.duplicates) + len(staged.skipped),
        "images_used": n_in,
        "skipped": staged.skipped,
        "duplicates": staged.duplicates,
        "video": staged.video,
        "original_size": list(staged.original_size),
        "sfm_image_size": list(staged.size),
    }
    _refuse_if_failed([G.images_gate(n_in, cfg.gates)], report)

    db = work / "database.db"
    scale = staged.size[1] / staged.original_size[1]  # --focal is in pixels of the (common) input size
    focal = cfg.focal or staged.exif_focal  # EXIF: only a starting point, refined by bundle adjustment
    report["input"]["focal_prior"] = {"source": "--focal" if cfg.focal else "exif" if staged.exif_focal else None,
                                      "px": focal * scale if focal else None}
    masks = None
    feature_masks = None
    if cfg.masks is not None:
        masks = {im.name: cv2.imread(str(im.mask), cv2.IMREAD_GRAYSCALE) > 0 for im in staged.images}
        feature_masks = R.write_feature_masks(masks, work / "feature_masks", cfg.mask_erode_px)
    masked = feature_masks is not None and cfg.mask_features == "always"
    method = "sequential" if (
        (staged.video is not None and n_in > SEQUENTIAL_MIN_FRAMES) or n_in > R.EXHAUSTIVE_MAX_IMAGES
    ) else "exhaustive"

    def features_and_matches(masked: bool) -> list:
        R.extract_features(db, staged_dir, staged.names, staged.size, cfg.camera_model,
                           focal * scale if focal else None, max(staged.size), threads=threads,
                           timeout=cfg.timeout, mask_dir=feature_masks if masked else None)
        R.match_features(db, method, threads, cfg.timeout)
        return R.pair_motions(db, cfg.gates.static_px, moving_px=cfg.gates.moving_px)

    with timer.stage("features"):  # features and matching (a stage each in the progress bar)
        motions = features_and_matches(masked)
    with timer.stage("matching"):
        fixed_camera = not (G.motion_gate(motions, cfg.gates).passed and G.mixed_motion_gate(motions, cfg.gates).passed)
        if feature_masks is not None and cfg.mask_features == "auto" and fixed_camera:
            # the background stayed put while the object moved: reconstruct the object's motion from its features
            logger.info("static background and moving object: extracting features inside the masks only")
            masked = True
            motions = features_and_matches(True)
    report["input"]["feature_masks"] = masked
    frac, n_pairs = G.static_pair_fraction(motions, cfg.gates)
    report["matching"] = {"method": method, "matched_pairs": n_pairs, "static_pair_fraction": round(frac, 4),
                          "motion_groups": G.mixed_motion(motions, cfg.gates)}
    _refuse_if_failed([G.motion_gate(motions, cfg.gates)], report)
    _refuse_if_failed([G.mixed_motion_gate(motions, cfg.gates, masked=masked)], report)

    with timer.stage("mapping"):
        best = R.map_images(db, staged_dir, work / "sparse", cfg.mapper, cfg.focal is not None, threads, cfg.seed,
                            cfg.timeout)
    if best is None:
        _refuse_if_failed([G.Gate("model_built", 0.0, ">= 1", False,
                                  "COLMAP could not build any model: no image pair with enough matches and "
                                  "parallax (did the camera move around the object?)")], report)
    model = R.load_sparse_model(best, staged.names)

    with timer.stage("gates"):
        gates = G.model_gates(model, n_in, cfg.gates, focal_fixed=cfg.focal is not None)
        report["reconstruction"] = _model_summary(model, staged)
        _refuse_if_failed(gates, report)
        try:
            model, sim, obj = N.normalize(model, masks, DEFAULT_CAMERA_DISTANCE)
        except ValueError as e:
            raise Refused([str(e)], report) from None
        vgate = G.viewpoint_gate(model.centers, np.zeros(3), cfg.gates)  # the object is the origin now
        report["normalization"] = {
            "centre_from": "masks" if masks is not None else "points",
            "object_points": int(obj.sum()),
            "scale": sim.scale,
            "centre_sfm": sim.centre.tolist(),
            "R_new_from_sfm": sim.R.tolist(),
            "camera_distance_median": float(np.median(np.linalg.norm(model.centers, axis=1))),
        }
        _refuse_if_failed([vgate], report)

        accepted, rejected = [], []
        for a, b in export.select_pairs(model.names, pairs_mode):
            n_co = G.covisible_points(model, a, b)
            if n_co >= cfg.gates.min_covisible:
                accepted.append((a, b))
            else:
                rejected.append({"a": _stem(a), "b": _stem(b), "covisible": n_co,
                                 "reason": f"{n_co} covisible points < {cfg.gates.min_covisible}"})
        report["pairs"] = {"mode": str(cfg.pairs), "candidates": len(accepted) + len(rejected),
                           "accepted": len(accepted), "rejected": len(rejected), "rejected_pairs": rejected}
        _refuse_if_failed([G.pairs_gate(len(accepted), cfg.gates)], report)

    with timer.stage("views"):
        out = _write(cfg, staged, model, obj, masks, accepted, report, timer, t_start)
    return out, report


def _stem(name: str) -> str:
    return Path(name).stem


def _model_summary(model: R.SparseModel, staged: I.StagedInput) -> dict:
    cam = model.camera
    n_in = len(staged.images)
    registered = set(model.names)
    disp, monotonic = radial_displacement(cam)
    return {
        "models_built": model.num_models,
        "registered": len(model.names),
        "registered_fraction": len(model.names) / max(n_in, 1),
        "unregistered": [im.source for im in staged.images if im.name not in registered],
        "points3D": int(len(model.points)),
        "mean_reprojection_error_px": model.mean_reprojection_error(),
        "track_length": {"mean": float(np.mean(model.track_length)) if len(model.points) else 0.0,
                         "median": float(np.median(model.track_length)) if len(model.points) else 0.0},
        "camera": {**cam.to_dict(), "focal_px": cam.focal, "focal_ratio": cam.focal / max(cam.width, cam.height),
                   "distortion_at_corner": disp, "distortion_monotonic": monotonic},
    }


def _write(cfg, staged, model, obj, masks, pairs, report, timer, t_start) -> Path:
    by_name = {im.name: im for im in staged.images}
    object_id = cfg.object_id or Path(cfg.video or cfg.images).stem
    K_pin = model.camera.K
    dropped: list[str] = []

    def views():
        for k, name in enumerate(tqdm(model.names, desc="views", unit="view", disable=None, leave=False)):
            im = by_name[name]
            mask = masks[name] if masks is not None else None
            box = V.mask_box(mask, model.camera, cfg.margin) if mask is not None else \
                V.points_box(model.points[obj], model.cam_from_world[k], K_pin, cfg.margin)
            if box is None:
                dropped.append(name)
                continue
            rgb = cv2.cvtColor(cv2.imread(str(staged.image_dir / name), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            out_rgb, out_mask, K = V.make_view(rgb, model.camera, box, cfg.size, mask)
            extra = {"source_image": im.source, "crop": box.to_list()}
            if staged.video is not None:
                extra["source_video"] = staged.video
            yield _stem(name), out_rgb, out_mask, K, model.cam_from_world[k], object_id, extra

    meta = export.sfm_meta(cfg.size, cfg.category)

    def finish(root: Path) -> None:
        report["views"] = {"written": len(model.names) - len(dropped), "dropped": [by_name[n].source for n in dropped]}
        report["pairs"]["written"] = n_written[0]
        report["status"] = "ok"
        report["timings_s"] = dict(timer.seconds, views=round(time.perf_counter() - timer.started, 3))
        report["timings_s"]["total"] = round(time.perf_counter() - t_start, 3)
        export.write_json(root / "report.json", report)
        R_w = model.cam_from_world[:, :3, :3]
        export.plot_trajectory(root / "trajectory.png", model.centers, R_w[:, 2, :], model.points, obj,
                               f"{object_id}: {len(model.names)}/{len(staged.images)} views, {len(pairs)} pairs")

    n_written = [0]

    def pair_ids():  # iterated after the views, so pairs of a dropped view are left out
        for a, b in pairs:
            if a not in dropped and b not in dropped:
                n_written[0] += 1
                yield _stem(a), _stem(b)

    return export.export_dataset(cfg.out, meta, views(), pair_ids(), finish, overwrite=cfg.force)
