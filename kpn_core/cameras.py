"""The camera model of rendered datasets: intrinsics, viewpoints and their domain randomisation.

The paper's viewpoints (:func:`sample_cameras`: direction uniform by area on the upper
hemisphere, aimed at the origin, then the centre shifted without re-aiming) and, on top,
the per-view lens, size, roll and off-centre draws (:func:`sample_views`). Every function
reads its settings from a :class:`kpn_core.render.RenderConfig`.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from . import config as kpn_config
from .geometry import intrinsics_from_fov, look_at

if TYPE_CHECKING:
    from .render import RenderConfig

# Half-width of the paper's view at the object (distance 30, 5-degree field of view):
# its jitter of 0.2 is relative to this, and ours is rescaled to the same fraction.
PAPER_HALF_WIDTH = 30.0 * math.tan(math.radians(2.5))
MAX_ELEVATION_DEG = 89.0  # look_at with up = +z degenerates when looking straight down


def intrinsics(cfg: RenderConfig, fov_deg: float | None = None) -> np.ndarray:
    """(3, 3) float64 K of the stored images (pixel-centre convention, centred), at ``fov_deg``
    (default: the lower end of ``cfg.fov_deg``)."""
    return intrinsics_from_fov(cfg.fov_range[0] if fov_deg is None else fov_deg, cfg.size, cfg.size).numpy()


def framing_distance(distance: float, fov_deg: float) -> float:
    """The camera distance at which a ``fov_deg`` lens frames the object as ``distance`` does
    through the DEFAULT_FOV_DEG lens: ``distance * tan(DEFAULT_FOV_DEG / 2) / tan(fov_deg / 2)``."""
    ref = math.tan(math.radians(kpn_config.DEFAULT_FOV_DEG) / 2)
    return distance * ref / math.tan(math.radians(fov_deg) / 2)


def view_distance(cfg: RenderConfig, fov_deg: float) -> float:
    """Camera distance at ``fov_deg`` before the scale draw: ``distance`` for a fixed field of view,
    else the :func:`framing_distance` of ``distance``."""
    lo, hi = cfg.fov_range
    if lo == hi:
        return cfg.distance
    return framing_distance(cfg.distance, fov_deg)


def jitter_scale(cfg: RenderConfig, distance: float | None = None, fov_deg: float | None = None) -> float:
    """Camera shift bound in object units: ``jitter`` rescaled from the paper's framing to ours
    (to the view's own distance and field of view when given)."""
    d = cfg.distance if distance is None else distance
    f = cfg.fov_range[0] if fov_deg is None else fov_deg
    return cfg.jitter * d * math.tan(math.radians(f) / 2) / PAPER_HALF_WIDTH


def sample_cameras(
    rng: np.random.Generator,
    n: int,
    cfg: RenderConfig,
    distance: np.ndarray | None = None,
    fov_deg: np.ndarray | None = None,
) -> np.ndarray:
    """Random cam_from_world matrices, the paper's viewpoint model.

    The viewing direction is uniform by area on the spherical zone between the
    elevations ``cfg.elevation_deg`` (sin(elevation) uniform) with uniform azimuth;
    the camera looks at the origin with up = +z, then its centre moves by
    U[-s, s]^3 (s = :func:`jitter_scale`) while its orientation stays. ``distance``
    and ``fov_deg`` (n,) give each view its own distance and jitter bound.

    Returns:
        (n, 4, 4) float64 cam_from_world (OpenCV axes).
    """
    lo, hi = (math.radians(min(e, MAX_ELEVATION_DEG)) for e in cfg.elevation_deg)
    elev = np.arcsin(rng.uniform(math.sin(lo), math.sin(hi), n))
    azim = rng.uniform(0.0, 2 * math.pi, n)
    d = np.full(n, cfg.distance) if distance is None else np.asarray(distance, dtype=np.float64)
    f = np.full(n, cfg.fov_range[0]) if fov_deg is None else np.asarray(fov_deg, dtype=np.float64)
    eye = d[:, None] * np.stack([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)], -1)
    bound = cfg.jitter * d * np.tan(np.radians(f) / 2) / PAPER_HALF_WIDTH
    shift = rng.uniform(-1.0, 1.0, (n, 3)) * bound[:, None]
    up = np.broadcast_to([0.0, 0.0, 1.0], (n, 3))
    # the orientation looking from eye at the origin, the centre moved by shift
    T = look_at(eye, np.zeros((n, 3)), up)
    T[:, :3, 3] = -np.einsum("nij,nj->ni", T[:, :3, :3], eye + shift)
    return T


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) the smallest rotation taking unit vector a to unit vector b (Rodrigues)."""
    v, c = np.cross(a, b), float(np.dot(a, b))
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def sample_views(
    cam_rng: np.random.Generator, view_rng: np.random.Generator, n: int, cfg: RenderConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Cameras with domain randomisation: the paper's viewpoints, then lens, size, roll, off-centre.

    Per view: field of view U(cfg.fov_deg), distance :func:`view_distance` divided by
    U[1 - scale, 1 + scale], the paper's viewpoint at that distance
    (:func:`sample_cameras`, from ``cam_rng``); then the camera turns about its own
    centre: a roll U(roll_deg) about the optical axis, and a turn that moves the image
    of the point it was aimed at by U[-shift, shift] x size pixels per axis. The
    stored K and cam_from_world are exactly those rendered with.

    Returns:
        cams (n, 4, 4) float64 cam_from_world; Ks (n, 3, 3) float64.
    """
    lo, hi = cfg.fov_range
    fov = view_rng.uniform(lo, hi, n) if hi > lo else np.full(n, lo)
    scale = view_rng.uniform(1 - cfg.scale, 1 + cfg.scale, n)
    roll = np.radians(view_rng.uniform(*cfg.roll_deg, n))
    off = view_rng.uniform(-cfg.shift, cfg.shift, (n, 2)) * cfg.size
    dist = np.array([view_distance(cfg, f) for f in fov]) / scale
    T = sample_cameras(cam_rng, n, cfg, distance=dist, fov_deg=fov)
    Ks = np.stack([intrinsics(cfg, f) for f in fov])
    for i in range(n):
        c, s_ = math.cos(roll[i]), math.sin(roll[i])
        R_roll = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
        target = np.linalg.inv(Ks[i]) @ np.array([Ks[i][0, 2] + off[i, 0], Ks[i][1, 2] + off[i, 1], 1.0])
        R_turn = _rotation_between(np.array([0.0, 0.0, 1.0]), target / np.linalg.norm(target))
        R_extra = R_turn @ R_roll
        T[i, :3, :3] = R_extra @ T[i, :3, :3]
        T[i, :3, 3] = R_extra @ T[i, :3, 3]
    return T, Ks
