"""Quality gates: decide whether a reconstruction is trustworthy enough to label with.

Wrong labels poison fine-tuning, so every gate is a plain, reported number with a
threshold (:class:`GateConfig`), and a sequence passes only when all of them pass.
Two gates run before mapping (:func:`images_gate`, :func:`motion_gate`: enough
distinct images, and the camera moved, judged from raw feature matches), the rest on
the model (:func:`model_gates`, :func:`viewpoint_gate`). Pairs are judged one by one
(:func:`covisible_points`, :func:`pairs_gate`).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from kpn_core.geometry import rotation_distance, vector_angle

from .camera import radial_displacement
from .reconstruct import PairMotion, SparseModel


@dataclass
class GateConfig:
    """Thresholds of the gates (defaults documented in docs/sfm.md).

    Pixel thresholds are in pixels of the staged images (longer side at most
    ``--max-image-size``).
    """

    min_images: int = 3  # distinct input images
    min_registered: int = 3
    min_registered_fraction: float = 0.5
    max_reprojection_error_px: float = 1.5
    min_track_length: float = 2.5  # mean number of views per 3D point
    min_focal_ratio: float = 0.3  # focal length / longer image side
    max_focal_ratio: float = 6.0
    max_distortion: float = 0.15  # radial displacement at the farthest corner / its radius
    min_covisible: int = 30  # 3D points seen by both views of a pair
    min_baseline_ratio: float = 0.1  # largest camera-centre distance / median scene depth
    min_rotation_spread_deg: float = 5.0  # largest relative rotation between two views
    min_viewpoint_spread_deg: float = 10.0  # largest angle between two views seen from the object
    static_px: float = 1.0  # a raw match that moved less than this did not move
    max_static_match_fraction: float = 0.5  # a pair with more static matches is a static pair
    max_static_pair_fraction: float = 0.5  # sequences with more static pairs are refused
    moving_px: float = 3.0  # a raw match that moved more than this moved
    min_motion_group: float = 0.2  # a pair is mixed when both its static and moving matches are this common
    max_mixed_pair_fraction: float = 0.5  # sequences with more mixed pairs (among moving ones) are refused

    def override(self, assignments: list[str]) -> GateConfig:
        """A copy with ``name=value`` assignments applied (values parsed by the field's type).

        Raises:
            ValueError: unknown name or a value of the wrong type.
        """
        fields = {f.name: f for f in dataclasses.fields(self)}
        changes = {}
        for item in assignments:
            name, sep, value = item.partition("=")
            name = name.strip().replace("-", "_")
            if not sep or name not in fields:
                raise ValueError(f"--gate {item!r}: expected NAME=VALUE with NAME one of {', '.join(fields)}")
            typ = int if fields[name].type in (int, "int") else float
            try:
                changes[name] = typ(value)
            except ValueError:
                raise ValueError(f"--gate {item!r}: {value!r} is not a valid {typ.__name__}") from None
            if not math.isfinite(changes[name]):
                raise ValueError(f"--gate {item!r}: the threshold must be a finite number")
        return dataclasses.replace(self, **changes)


@dataclass
class Gate:
    """One gate's verdict: the measured value against its threshold."""

    name: str
    value: float
    threshold: str  # e.g. ">= 0.5", "in [0.3, 6]"
    passed: bool
    reason: str  # why it failed ("" when passed)

    def to_dict(self) -> dict:
        v = None if self.value is None or not math.isfinite(self.value) else round(float(self.value), 6)
        return {
            "name": self.name,
            "value": v,
            "threshold": self.threshold,
            "passed": self.passed,
            "reason": self.reason,
        }


def at_least(name: str, value: float, lo: float, reason: str) -> Gate:
    ok = bool(np.isfinite(value) and value >= lo)
    return Gate(name, float(value), f">= {lo:g}", ok, "" if ok else reason)


def at_most(name: str, value: float, hi: float, reason: str) -> Gate:
    ok = bool(np.isfinite(value) and value <= hi)
    return Gate(name, float(value), f"<= {hi:g}", ok, "" if ok else reason)


def static_pair_fraction(motions: list[PairMotion], cfg: GateConfig) -> tuple[float, int]:
    """Fraction of matched pairs whose raw matches mostly stayed put, and the pair count."""
    if not motions:
        return 0.0, 0
    static = [m.static_fraction > cfg.max_static_match_fraction for m in motions]
    return float(np.mean(static)), len(motions)


def images_gate(num_images: int, cfg: GateConfig) -> Gate:
    """Enough distinct images to reconstruct anything (checked before any SfM)."""
    return at_least(
        "distinct_images",
        num_images,
        cfg.min_images,
        f"only {num_images} distinct image(s); need at least {cfg.min_images} views from a moving camera",
    )


def motion_gate(motions: list[PairMotion], cfg: GateConfig) -> Gate:
    """The camera moved, judged from raw matches before mapping.

    A camera that did not move (or an object moved in front of a static camera and
    a textured background) leaves most raw matches at the same pixel in both views.
    """
    frac, n = static_pair_fraction(motions, cfg)
    return at_most(
        "static_pair_fraction",
        frac,
        cfg.max_static_pair_fraction,
        f"the camera did not move: in {round(frac * n)} of {n} matched image pairs most features stayed "
        f"within {cfg.static_px:g} px (static camera, or only the object moved in front of it)",
    )


def mixed_motion(motions: list[PairMotion], cfg: GateConfig) -> dict:
    """Two motions in one sequence: a still background and something moving before it.

    Among the *moving* pairs (at least ``min_motion_group`` of their raw matches moved
    more than ``moving_px``), a pair is *mixed* when at least ``min_motion_group`` of
    its matches also stayed within ``static_px``: a fixed camera's background, while
    the object in front of it moved. A moving camera leaves almost no raw match in
    place (measured: 2 % of the castle's moving pairs are mixed with object masks, all
    of them without), so the two groups' motions are compared pair by pair.

    Returns:
        ``moving_pairs``, ``mixed_pairs``, ``mixed_pair_fraction`` (of the moving pairs),
        ``static_fraction_median`` (static share of the matches in moving pairs) and
        ``moving_motion_median_px`` (median displacement of their moving matches).
    """
    moving = [m for m in motions if m.moving_fraction >= cfg.min_motion_group]
    mixed = [m for m in moving if m.static_fraction >= cfg.min_motion_group]
    return {
        "moving_pairs": len(moving),
        "mixed_pairs": len(mixed),
        "mixed_pair_fraction": len(mixed) / len(moving) if moving else 0.0,
        "static_fraction_median": float(np.median([m.static_fraction for m in moving])) if moving else 0.0,
        "moving_motion_median_px": float(np.median([m.moving_motion for m in moving])) if moving else 0.0,
    }


def mixed_motion_gate(motions: list[PairMotion], cfg: GateConfig, masked: bool = False) -> Gate:
    """Refuse a sequence whose background stayed put while the object moved (before mapping).

    SfM on such a sequence mixes the background's stillness with the object's motion
    and returns poses that are neither (the castel sequence without masks: 17 % lens
    distortion, or poses degrees off); features restricted to the object (``--masks``)
    reconstruct the object's motion instead.
    """
    mm = mixed_motion(motions, cfg)
    frac = mm["mixed_pair_fraction"]
    hint = ("the masks let in too much static background" if masked else
            "pass --masks with the object's masks (sfm-labels masks can make them)")
    return at_most(
        "mixed_pair_fraction", frac, cfg.max_mixed_pair_fraction,
        f"two motions: in {mm['mixed_pairs']} of {mm['moving_pairs']} moving image pairs "
        f"{100 * mm['static_fraction_median']:.0f}% of the features stayed within {cfg.static_px:g} px while others "
        f"moved {mm['moving_motion_median_px']:.0f} px (an object moved in front of a fixed camera and background): "
        + hint,
    )


def rotation_spread_deg(cam_from_world: np.ndarray) -> float:
    """Largest rotation angle between two cameras, in degrees.

    Args:
        cam_from_world: (N, 4, 4).
    """
    R = np.asarray(cam_from_world)[:, :3, :3]
    return float(np.degrees(rotation_distance(R[:, None], R[None]).max())) if len(R) > 1 else 0.0


def baseline_ratio(model: SparseModel) -> float:
    """Largest distance between two camera centres over the median depth of the observed points.

    Scale-free: a tripod pan, or a camera that barely moved, gives a ratio near 0, so
    the depth of the object (and any relative pose's translation) is not observable.
    """
    c = model.centers
    if len(c) < 2:
        return 0.0
    spread = float(np.max(np.linalg.norm(c[:, None] - c[None], axis=-1)))
    depths = []
    for k, name in enumerate(model.names):
        X = model.points[model.obs_point[name]]
        depths.append(X @ model.cam_from_world[k, :3, :3].T[:, 2] + model.cam_from_world[k, 2, 3])
    d = np.concatenate(depths) if depths else np.zeros(0)
    d = d[d > 0]
    return spread / float(np.median(d)) if len(d) else 0.0


def viewpoint_spread_deg(centers: np.ndarray, target: np.ndarray) -> float:
    """Largest angle between two camera centres as seen from ``target`` (the object), degrees."""
    v = np.asarray(centers) - target
    return float(np.degrees(vector_angle(v[:, None], v[None]).max())) if len(v) > 1 else 0.0


def model_gates(model: SparseModel, num_images: int, cfg: GateConfig, focal_fixed: bool = False) -> list[Gate]:
    """Gates on the reconstruction itself (everything but the pairs and the object).

    Args:
        model: the largest model.
        num_images: distinct images given to COLMAP.
        focal_fixed: the focal length was given by the user (its gate then passes).
    """
    n = len(model.names)
    cam = model.camera
    focal_ratio = cam.focal / max(cam.width, cam.height)
    disp, monotonic = radial_displacement(cam)
    track = float(np.mean(model.track_length)) if len(model.track_length) else 0.0
    err = model.mean_reprojection_error()
    gates = [
        at_least(
            "registered_images", n, cfg.min_registered, f"only {n} image(s) registered; need {cfg.min_registered}"
        ),
        at_least(
            "registered_fraction",
            n / max(num_images, 1),
            cfg.min_registered_fraction,
            f"only {n} of {num_images} images registered",
        ),
        at_most(
            "mean_reprojection_error_px",
            err,
            cfg.max_reprojection_error_px,
            f"mean reprojection error {err:.2f} px is too large",
        ),
        at_least(
            "mean_track_length", track, cfg.min_track_length, f"3D points are seen by only {track:.2f} views on average"
        ),
    ]
    focal_ok = focal_fixed or cfg.min_focal_ratio <= focal_ratio <= cfg.max_focal_ratio
    gates.append(
        Gate(
            "focal_ratio",
            focal_ratio,
            f"in [{cfg.min_focal_ratio:g}, {cfg.max_focal_ratio:g}]",
            bool(focal_ok),
            "" if focal_ok else f"implausible focal length {cam.focal:.0f} px ({focal_ratio:.2f} x the image size)",
        )
    )
    dist_ok = disp <= cfg.max_distortion and monotonic
    gates.append(
        Gate(
            "distortion",
            disp,
            f"<= {cfg.max_distortion:g}, monotonic",
            bool(dist_ok),
            ""
            if dist_ok
            else (
                f"implausible lens distortion: it moves the image corner by {100 * disp:.0f}% of its radius"
                + ("" if monotonic else " and folds the image over")
            ),
        )
    )
    base = baseline_ratio(model)
    gates.append(
        at_least(
            "baseline_ratio",
            base,
            cfg.min_baseline_ratio,
            f"the camera barely moved: camera centres span {base:.3f} x the scene depth",
        )
    )
    rot = rotation_spread_deg(model.cam_from_world)
    gates.append(
        at_least(
            "rotation_spread_deg",
            rot,
            cfg.min_rotation_spread_deg,
            f"the camera barely turned: at most {rot:.1f} deg between two views",
        )
    )
    return gates


def viewpoint_gate(centers: np.ndarray, target: np.ndarray, cfg: GateConfig) -> Gate:
    """Enough different viewpoints of the object (needs the object centre, so after normalization)."""
    spread = viewpoint_spread_deg(centers, target)
    return at_least(
        "viewpoint_spread_deg",
        spread,
        cfg.min_viewpoint_spread_deg,
        f"the views cover only {spread:.1f} deg around the object",
    )


def pairs_gate(num_accepted: int, cfg: GateConfig) -> Gate:
    """At least one pair survived the covisibility check."""
    return at_least("accepted_pairs", num_accepted, 1, f"no pair of views shares {cfg.min_covisible} 3D points")


def covisible_points(model: SparseModel, a: str, b: str) -> int:
    """Number of 3D points observed in both images ``a`` and ``b``."""
    return int(np.intersect1d(model.obs_point[a], model.obs_point[b]).size)


def failed(gates: list[Gate]) -> list[Gate]:
    return [g for g in gates if not g.passed]
