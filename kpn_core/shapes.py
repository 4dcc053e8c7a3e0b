"""Object instances to render: procedural categories and user mesh files.

Every instance lives in the canonical object frame of docs/conventions.md: +x is the
object's front, +z up, right-handed (so +y is the object's left), centred on its
bounding box, longest bounding-box side spanning [-1, 1].

Procedural categories (``car``, ``chair``, ``plane``) are assembled from simple
parts (boxes, convex hulls, cylinders, lofted bodies) whose proportions, optional
parts, colours and textures are drawn from a ``numpy.random.Generator``; each comes
with named landmarks in the style of human keypoint labels (:data:`LANDMARK_NAMES`).
The parts are textured through one per-instance texture atlas (one tile per part:
base colour times a random pattern) so that the surfaces carry features a SIFT
detector can match, which matters to anyone running SfM on these renders.

Mesh files (``load_mesh_file`` / ``discover_mesh_files``) are any trimesh-loadable
OBJ/GLB/GLTF/PLY/OFF/STL; they have no landmarks.

One module of about 550 lines on purpose: the three generators share the part
builders and the texture atlas, and read best next to them.
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import trimesh

logger = logging.getLogger(__name__)

CATEGORIES = ("car", "chair", "plane")

# Left/right are the object's own: +y is its left side (x forward, z up, right-handed).
LANDMARK_NAMES: dict[str, tuple[str, ...]] = {
    "car": (
        "front_left_wheel", "front_right_wheel", "rear_left_wheel", "rear_right_wheel",  # hub centres, outer face
        "left_headlight", "right_headlight", "left_taillight", "right_taillight",  # lamp centres, outer face
        "roof_front_left", "roof_front_right", "roof_rear_left", "roof_rear_right",  # roof corners
    ),
    "chair": (
        "front_left_foot", "front_right_foot", "rear_left_foot", "rear_right_foot",  # leg ends on the floor
        "seat_front_left", "seat_front_right", "seat_rear_left", "seat_rear_right",  # seat top corners
        "back_top_left", "back_top_right",  # top corners of the backrest (front face)
    ),
    "plane": (
        "nose", "fin_top",
        "left_wing_tip", "right_wing_tip",  # leading edge at the tip
        "left_wing_root", "right_wing_root",  # leading edge where the wing meets the fuselage
        "left_tailplane_tip", "right_tailplane_tip",
    ),
}

MESH_SUFFIXES = (".obj", ".glb", ".gltf", ".ply", ".off", ".stl")

# ShapeNet v2 ("models/model_normalized.obj") models have +y up and face -z (a car's
# front, a plane's nose and the side of a chair one sits facing point to -z). The
# rotation to the canonical frame maps -z -> +x (front) and +y -> +z (up); right-
# handedness then forces +x -> -y. As a matrix on column vectors:
# canonical = SHAPENET_TO_CANONICAL @ shapenet (a proper rotation, det +1).
SHAPENET_TO_CANONICAL = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])

ATLAS_GRID = 4  # the texture atlas holds ATLAS_GRID x ATLAS_GRID part tiles
TILE_PX = 128
TILE_MARGIN = 0.06  # fraction of a tile kept free so filtering never bleeds into a neighbour


@dataclass
class Instance:
    """One object to render, in the canonical object frame.

    Attributes:
        mesh: triangle mesh; procedural ones carry ``TextureVisuals`` (uv + atlas image),
            mesh files whatever visuals their file had.
        landmarks: (L, 3) float64 named points in the object frame, or None (mesh files).
        landmark_names: L names, fixed per category (empty for mesh files).
        source: where it came from ("procedural:car" or the mesh file path).
    """

    mesh: trimesh.Trimesh
    landmarks: np.ndarray | None
    landmark_names: tuple[str, ...]
    source: str


# ----------------------------------------------------------------------------- parts


@dataclass
class _Part:
    """A piece of an instance before assembly: geometry plus its texture tile."""

    mesh: trimesh.Trimesh
    color: np.ndarray  # (3,) float RGB in [0, 1]
    pattern: str  # see _tile
    bright: bool = False  # lamps: not darkened by the pattern


def _box(extents, center, transform: np.ndarray | None = None) -> trimesh.Trimesh:
    """Axis-aligned box of ``extents`` centred on ``center`` (then ``transform``)."""
    m = trimesh.creation.box(extents=extents)
    m.apply_translation(center)
    if transform is not None:
        m.apply_transform(transform)
    return m


def _hull(points) -> trimesh.Trimesh:
    """Convex hull of (N, 3) points (trapezoid prisms, wings, car bodies)."""
    return trimesh.convex.convex_hull(np.asarray(points, dtype=np.float64))


def _cylinder(radius: float, length: float, center, axis: str, sections: int = 20) -> trimesh.Trimesh:
    """Closed cylinder along the x, y or z axis."""
    m = trimesh.creation.cylinder(radius=radius, height=length, sections=sections)
    if axis == "x":
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    elif axis == "y":
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    m.apply_translation(center)
    return m


def _loft_x(xs, radii, zs, sections: int = 18, squash: float = 1.0) -> trimesh.Trimesh:
    """Closed body of revolution along x: rings of ``radii`` at stations ``xs`` centred at height ``zs``.

    ``squash`` scales the ring's z extent (an elliptic cross-section). The end rings
    are capped by a point so the body is watertight.
    """
    xs, radii, zs = (np.asarray(a, dtype=np.float64) for a in (xs, radii, zs))
    ang = np.linspace(0, 2 * np.pi, sections, endpoint=False)
    rings = np.stack(
        [
            np.stack([np.full_like(ang, x), r * np.cos(ang), z + squash * r * np.sin(ang)], -1)
            for x, r, z in zip(xs, radii, zs, strict=True)
        ]
    )  # (S, A, 3)
    n_st, n_a = rings.shape[:2]
    verts = np.concatenate([rings.reshape(-1, 3), [[xs[0], 0, zs[0]], [xs[-1], 0, zs[-1]]]])
    start, end = n_st * n_a, n_st * n_a + 1
    faces = []
    for s in range(n_st - 1):
        for a in range(n_a):
            i0, i1 = s * n_a + a, s * n_a + (a + 1) % n_a
            j0, j1 = i0 + n_a, i1 + n_a
            faces += [[i0, j0, j1], [i0, j1, i1]]
    for a in range(n_a):
        faces.append([start, a, (a + 1) % n_a])
        last = (n_st - 1) * n_a
        faces.append([end, last + (a + 1) % n_a, last + a])
    m = trimesh.Trimesh(verts, np.array(faces), process=True)
    trimesh.repair.fix_normals(m)
    return m


def _random_color(rng: np.random.Generator, lo: float = 0.15, hi: float = 0.95) -> np.ndarray:
    """A saturated-ish random RGB colour (HSV sampled) in [0, 1]."""
    h, s, v = rng.uniform(0, 1), rng.uniform(0.35, 0.9), rng.uniform(lo, hi)
    hsv = np.uint8([[[int(h * 179), int(s * 255), int(v * 255)]]])
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float64) / 255.0


# ----------------------------------------------------------------------------- categories


def _car(rng: np.random.Generator) -> tuple[list[_Part], np.ndarray]:
    """Car parts and its 12 landmarks (units: roughly metres, before normalization)."""
    L = rng.uniform(3.6, 4.9)  # length (x)
    W = rng.uniform(1.55, 2.0)  # width (y)
    r = rng.uniform(0.28, 0.42)  # wheel radius
    tw = rng.uniform(0.18, 0.3)  # tyre width
    clear = r * rng.uniform(0.45, 0.75)  # body bottom height
    hb = rng.uniform(0.45, 0.8)  # body height
    z0, z1 = clear, clear + hb
    # Top of the vertical front/rear faces (the lamps sit on them), above the axles.
    zf = max(z0 + hb * rng.uniform(0.5, 0.75), r + 0.15)
    # Slopes of the body's top edges: the bonnet's front edge is rounded off more than the boot's,
    # one of the front/back cues real cars give (the O-Net needs them, docs/results.md).
    hood, trunk = rng.uniform(0.2, 0.4), rng.uniform(0.03, 0.18)
    tuck = rng.uniform(0.0, 0.08)  # top of the body slightly narrower than the bottom
    y, yt = W / 2, W / 2 - tuck
    body = _hull(
        [[sx * L / 2, sy * y, z] for sx in (-1, 1) for sy in (-1, 1) for z in (z0, zf)]
        + [[L / 2 - hood, sy * yt, z1] for sy in (-1, 1)]
        + [[-L / 2 + trunk, sy * yt, z1] for sy in (-1, 1)]
    )
    # Cabin: a trapezoid prism (windscreen and rear window sloped); its placement
    # along x and its length make sedans, hatchbacks and vans. As on real cars, the
    # cabin sits behind the middle (bonnet longer than boot) and the windscreen is
    # raked more than the rear window: front/back cues for the orientation network.
    hc = rng.uniform(0.35, 0.65)
    cab_len = L * rng.uniform(0.38, 0.58)
    cab_c = L * rng.uniform(-0.16, -0.04)
    b0, b1 = cab_c - cab_len / 2, cab_c + cab_len / 2
    ws, rw = cab_len * rng.uniform(0.24, 0.38), cab_len * rng.uniform(0.04, 0.16)  # windscreen / rear window run
    yc, yr = yt - rng.uniform(0.02, 0.08), yt - rng.uniform(0.1, 0.22)
    z2 = z1 + hc
    roof = [[b1 - ws, yr, z2], [b1 - ws, -yr, z2], [b0 + rw, yr, z2], [b0 + rw, -yr, z2]]
    cabin = _hull([[bx, sy * yc, z1 - 0.02] for bx in (b0, b1) for sy in (-1, 1)] + roof)

    body_col = _random_color(rng)
    glass = np.array([0.12, 0.16, 0.22]) * rng.uniform(0.7, 1.4)
    # A body-coloured roof panel on the glass cabin; the roof landmarks are its top corners.
    tr = rng.uniform(0.03, 0.06)
    roof_top = [[x, y_, z2 + tr] for x, y_, _ in roof]
    roof_panel = _hull([[x, y_, z2 - 0.01] for x, y_, _ in roof] + roof_top)
    parts = [
        _Part(body, body_col, rng.choice(["noise", "stripes", "speckle"])),
        _Part(cabin, glass, "grid"),
        _Part(roof_panel, body_col, "noise"),
    ]

    wb = L * rng.uniform(0.55, 0.68)  # wheelbase
    wx = L * rng.uniform(-0.04, 0.04)
    tyre, hub = np.array([0.06, 0.06, 0.07]), np.full(3, rng.uniform(0.45, 0.85))
    wheel_lm = []
    for sx in (1, -1):  # front, rear
        for sy in (1, -1):  # left, right
            cx, cy = wx + sx * wb / 2, sy * (y - tw / 2 + 0.03)
            parts.append(_Part(_cylinder(r, tw, [cx, cy, r], "y", 24), tyre, "speckle"))
            hub_w = 0.02
            hub_y = cy + sy * (tw / 2 + hub_w / 2 - 0.005)
            parts.append(_Part(_cylinder(0.55 * r, hub_w, [cx, hub_y, r], "y", 16), hub, "spokes"))
            wheel_lm.append([cx, hub_y + sy * hub_w / 2, r])

    # Lamps: thin boxes proud of the vertical front/rear faces.
    lw, lh, ld = W * rng.uniform(0.12, 0.22), (zf - z0) * rng.uniform(0.2, 0.4), 0.03
    lz = max(zf - lh / 2 - (zf - z0) * rng.uniform(0.05, 0.2), r + lh / 2 + 0.01)  # lamps above the axles
    ly = y - lw / 2 - W * rng.uniform(0.03, 0.1)
    head, tail = np.array([1.0, 0.97, 0.8]), np.array([0.85, 0.05, 0.05])
    # A dark grille between the headlights (front only): another front/back cue.
    gw = 2 * ly - lw - W * rng.uniform(0.02, 0.08)
    parts.append(_Part(_box([ld, max(gw, 0.2), lh * 0.8], [L / 2 + ld / 2 - 0.015, 0.0, lz]), np.full(3, 0.05), "grid"))
    lamp_lm = []
    for sx, col in ((1, head), (-1, tail)):
        for sy in (1, -1):
            cx = sx * (L / 2 + ld / 2 - 0.01)
            parts.append(_Part(_box([ld, lw, lh], [cx, sy * ly, lz]), col, "flat", bright=True))
            lamp_lm.append([sx * (L / 2 + ld - 0.01), sy * ly, lz])
    roof_lm = roof_top  # front-left, front-right, rear-left, rear-right
    landmarks = np.array(wheel_lm + lamp_lm + roof_lm, dtype=np.float64)
    return parts, landmarks


def _chair(rng: np.random.Generator) -> tuple[list[_Part], np.ndarray]:
    """Chair parts and its 10 landmarks; +x is the side one sits facing."""
    D, W = rng.uniform(0.4, 0.6), rng.uniform(0.4, 0.62)  # seat depth (x), width (y)
    hs, ts = rng.uniform(0.38, 0.55), rng.uniform(0.03, 0.08)  # seat top height, thickness
    lt = rng.uniform(0.025, 0.06)  # leg thickness
    inset = rng.uniform(0.0, 0.06)
    round_legs = rng.uniform() < 0.4
    wood = _random_color(rng, 0.2, 0.8)
    cushion = _random_color(rng) if rng.uniform() < 0.6 else wood
    parts = [_Part(_box([D, W, ts], [0, 0, hs - ts / 2]), cushion, rng.choice(["weave", "noise", "checker"]))]
    foot_lm, seat_lm = [], []
    for sx in (1, -1):
        for sy in (1, -1):
            lx, ly = sx * (D / 2 - inset - lt / 2), sy * (W / 2 - inset - lt / 2)
            h = hs - ts
            leg = _cylinder(lt / 2, h, [lx, ly, h / 2], "z", 12) if round_legs else _box([lt, lt, h], [lx, ly, h / 2])
            parts.append(_Part(leg, wood, "grain"))
            foot_lm.append([lx, ly, 0.0])
            seat_lm.append([sx * D / 2, sy * W / 2, hs])
    # Backrest: a slab standing on the rear edge of the seat, tilted back about y.
    hb, tb = rng.uniform(0.35, 0.6), rng.uniform(0.025, 0.06)
    wb = W * rng.uniform(0.75, 1.0)
    tilt = np.radians(rng.uniform(0, 15))
    pivot = np.array([-D / 2 + tb / 2, 0.0, hs])
    R = trimesh.transformations.rotation_matrix(-tilt, [0, 1, 0], pivot)  # top moves towards -x
    back = _box([tb, wb, hb], pivot + [0, 0, hb / 2], R)
    parts.append(_Part(back, cushion, rng.choice(["weave", "stripes", "noise"])))
    top = [[-D / 2 + tb, sy * wb / 2, hs + hb] for sy in (1, -1)]  # front face of the backrest, top corners
    back_lm = trimesh.transformations.transform_points(np.array(top), R).tolist()
    if rng.uniform() < 0.4:  # armrests with a front post each
        ha, ta = rng.uniform(0.18, 0.3), rng.uniform(0.03, 0.06)
        for sy in (1, -1):
            ay = sy * (W / 2 - ta / 2)
            parts.append(_Part(_box([D * 0.9, ta, ta], [-D * 0.05, ay, hs + ha]), wood, "grain"))
            parts.append(_Part(_box([ta, ta, ha], [D * 0.35, ay, hs + ha / 2]), wood, "grain"))
    landmarks = np.array(foot_lm + seat_lm + back_lm, dtype=np.float64)
    return parts, landmarks


def _wing(
    x_root: float,
    chord_root: float,
    chord_tip: float,
    span: float,
    sweep: float,
    z: float,
    dihedral: float,
    thick: float,
    side: int,
    y0: float = 0.0,
) -> trimesh.Trimesh:
    """One half-wing (or tailplane) as the hull of its root and tip sections.

    ``x_root`` is the root leading edge; the tip leading edge is ``sweep`` further aft
    and ``span * tan(dihedral)`` higher; ``side`` is +1 (left, +y) or -1 (right).
    """
    pts = []
    for yy, xl, c, zz, t in (
        (y0, x_root, chord_root, z, thick),
        (y0 + span, x_root - sweep, chord_tip, z + span * np.tan(dihedral), thick * 0.5),
    ):
        for dx in (0.0, -c):
            for dz in (-t / 2, t / 2):
                pts.append([xl + dx, side * yy, zz + dz])
    return _hull(pts)


def _plane(rng: np.random.Generator) -> tuple[list[_Part], np.ndarray]:
    """Aeroplane parts and its 8 landmarks; +x is the nose."""
    Lf, R = rng.uniform(3.0, 4.5), rng.uniform(0.17, 0.3)  # fuselage length, radius
    nose_len, tail_len = Lf * rng.uniform(0.1, 0.18), Lf * rng.uniform(0.22, 0.32)
    up = R * rng.uniform(0.3, 0.8)  # tail upsweep
    xn, xt = Lf / 2, -Lf / 2
    xs = [xn, xn - 0.25 * nose_len, xn - 0.6 * nose_len, xn - nose_len, xt + tail_len, xt + 0.3 * tail_len, xt]
    rs = [0.0, 0.55 * R, 0.85 * R, R, R, 0.5 * R, 0.12 * R]
    zs = [-0.2 * R, -0.1 * R, 0, 0, 0, up * 0.7, up]
    xs[0] -= 1e-3  # a zero-radius ring is a point; keep stations distinct
    fuselage = _loft_x(xs, np.maximum(rs, 1e-3), zs, sections=20)
    body_col = _random_color(rng, 0.5, 0.98) if rng.uniform() < 0.7 else np.full(3, rng.uniform(0.6, 0.95))
    trim = _random_color(rng)
    parts = [_Part(fuselage, body_col, rng.choice(["stripes", "noise", "speckle"]))]

    span = Lf * rng.uniform(0.38, 0.6)  # half span
    cr, ct = Lf * rng.uniform(0.16, 0.26), 0.0
    ct = cr * rng.uniform(0.25, 0.6)
    sweep = span * np.tan(np.radians(rng.uniform(0, 35)))
    xw = Lf * rng.uniform(0.08, 0.2)  # wing root leading edge (x)
    zw = R * rng.uniform(-0.7, 0.6)  # low / mid / high wing
    dih = np.radians(rng.uniform(-2, 7))
    tw = R * 0.35
    y_root = np.sqrt(max(R**2 - zw**2, 1e-6))  # where the wing's leading edge leaves the fuselage
    wing_lm, root_lm = [], []
    for side in (1, -1):
        parts.append(_Part(_wing(xw, cr, ct, span, sweep, zw, dih, tw, side), body_col, "panels"))
        wing_lm.append([xw - sweep, side * span, zw + span * np.tan(dih)])
        # The half-wing starts on the centre plane; its leading edge meets the fuselage
        # surface at |y| = y_root, sweep * y_root / span aft of the root.
        root_lm.append([xw - sweep * y_root / span, side * y_root, zw + y_root * np.tan(dih)])
    if rng.uniform() < 0.6:  # engines under the wings
        n_per_side = 1 if rng.uniform() < 0.7 else 2
        er, el = R * rng.uniform(0.35, 0.55), cr * rng.uniform(0.6, 0.9)
        for side in (1, -1):
            for k in range(n_per_side):
                frac = (k + 1) / (n_per_side + 1) * rng.uniform(0.8, 1.1)
                ey = side * span * frac
                ex = xw - sweep * frac + el * 0.35
                ez = zw + span * frac * np.tan(dih) - tw / 2 - er * 0.9
                parts.append(_Part(_cylinder(er, el, [ex - el / 2, ey, ez], "x", 16), trim, "speckle"))
    # Tail: tailplane halves and a vertical fin at the rear.
    ts = span * rng.uniform(0.3, 0.45)
    tcr = cr * rng.uniform(0.45, 0.7)
    tsweep = ts * np.tan(np.radians(rng.uniform(10, 35)))
    xtp = xt + tcr * rng.uniform(0.9, 1.3)
    ztp = up * rng.uniform(0.5, 0.9)
    tail_lm = []
    for side in (1, -1):
        parts.append(_Part(_wing(xtp, tcr, tcr * 0.5, ts, tsweep, ztp, 0.0, tw * 0.6, side), body_col, "panels"))
        tail_lm.append([xtp - tsweep, side * ts, ztp])
    fh = ts * rng.uniform(0.8, 1.3)
    fcr = tcr * rng.uniform(1.0, 1.4)
    fsweep = fh * np.tan(np.radians(rng.uniform(25, 45)))
    xf = xt + fcr * rng.uniform(0.95, 1.1)
    zf0 = up * 0.5
    fin_pts = [
        [xl + dx, sy * t / 2, zz]
        for xl, c, zz, t in ((xf, fcr, zf0, tw * 0.6), (xf - fsweep, fcr * 0.5, zf0 + fh, tw * 0.3))
        for dx in (0.0, -c)
        for sy in (1, -1)
    ]
    parts.append(_Part(_hull(fin_pts), trim, "stripes"))
    nose = [xs[0], 0.0, zs[0]]  # the tip of the lofted nose
    fin_top = [xf - fsweep, 0.0, zf0 + fh]
    landmarks = np.array([nose, fin_top] + wing_lm + root_lm + tail_lm, dtype=np.float64)
    return parts, landmarks


_BUILDERS = {"car": _car, "chair": _chair, "plane": _plane}


# ----------------------------------------------------------------------------- texture


def _tile(rng: np.random.Generator, color: np.ndarray, pattern: str, bright: bool) -> np.ndarray:
    """(TILE_PX, TILE_PX, 3) uint8 texture tile: ``color`` modulated by a random pattern.

    Patterns mix a few octaves of blurred noise with structure (stripes, checks, a
    grid, spokes, wood grain) so a surface has corners and blobs for a feature
    detector, and no two instances share a texture.
    """
    n = TILE_PX
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float32) / n
    coarse = cv2.resize(rng.uniform(-1, 1, (6, 6)).astype(np.float32), (n, n), interpolation=cv2.INTER_CUBIC)
    fine = cv2.GaussianBlur(rng.uniform(-1, 1, (n, n)).astype(np.float32), (0, 0), 1.2)
    f = rng.uniform(4, 12)
    if pattern == "stripes":
        s = 0.5 + 0.5 * np.sign(np.sin(2 * np.pi * f * (xx * np.cos(a := rng.uniform(0, np.pi)) + yy * np.sin(a))))
        m = 0.75 + 0.25 * s
    elif pattern in ("checker", "grid", "panels", "weave"):
        k = int(f)
        cells = (np.floor(xx * k) + np.floor(yy * k)) % 2
        lines = ((xx * k) % 1 < 0.08) | ((yy * k) % 1 < 0.08)
        m = {
            "checker": 0.7 + 0.3 * cells,
            "grid": 1.0 - 0.5 * lines,
            "panels": 1.0 - 0.3 * lines,
            "weave": 0.8 + 0.2 * cells - 0.2 * lines,
        }[pattern]
    elif pattern == "spokes":
        ang = np.arctan2(yy - 0.5, xx - 0.5)
        m = 0.6 + 0.4 * (np.cos(ang * int(rng.integers(4, 8))) > 0)
    elif pattern == "grain":
        m = 0.8 + 0.2 * np.sin(2 * np.pi * (f * 2 * yy + 2 * coarse))
    else:  # "noise", "speckle", "flat"
        m = np.ones_like(xx)
    amp = {"flat": 0.05, "speckle": 0.35}.get(pattern, 0.2)
    m = m * (1.0 + 0.5 * amp * coarse + amp * fine)
    if pattern != "flat":  # light and dark spots: blobs at several scales for a DoG/SIFT detector
        spots = np.zeros((n, n), np.float32)
        for _ in range(int(rng.integers(12, 30))):
            centre = tuple(int(c) for c in rng.integers(0, n, 2))
            cv2.circle(
                spots, centre, int(rng.uniform(0.01, 0.06) * n) + 1, float(rng.choice([-1.0, 1.0])), -1, cv2.LINE_AA
            )
        m = m * (1.0 + 0.3 * cv2.GaussianBlur(spots, (0, 0), 0.6))
    if bright:
        m = 0.9 + 0.1 * (m - m.mean())
    rgb = np.clip(m[..., None] * color[None, None, :], 0, 1)
    return (rgb * 255 + 0.5).astype(np.uint8)


def _box_uv(mesh: trimesh.Trimesh) -> np.ndarray:
    """(F, 3, 2) per-corner uv in [0, 1]^2 by box projection in the part's bounding box.

    Each face is projected along its dominant normal axis onto the other two axes,
    scaled by the part's extent, so textures are undistorted on flat faces.
    """
    lo, hi = mesh.bounds
    span = np.maximum(hi - lo, 1e-9)
    tri = (mesh.triangles - lo) / span  # (F, 3, 3) in [0, 1]
    axis = np.abs(mesh.face_normals).argmax(axis=1)
    others = np.array([[1, 2], [0, 2], [0, 1]])[axis]  # (F, 2)
    return np.take_along_axis(tri, others[:, None, :].repeat(3, axis=1), axis=2)


def _assemble(parts: list[_Part], rng: np.random.Generator) -> trimesh.Trimesh:
    """Merge parts into one mesh with unmerged (flat-shaded) vertices and one texture atlas."""
    if len(parts) > ATLAS_GRID**2:
        raise ValueError(f"{len(parts)} parts do not fit a {ATLAS_GRID}x{ATLAS_GRID} atlas")
    atlas = np.zeros((ATLAS_GRID * TILE_PX, ATLAS_GRID * TILE_PX, 3), np.uint8)
    verts, uvs = [], []
    for k, part in enumerate(parts):
        r, c = divmod(k, ATLAS_GRID)
        atlas[r * TILE_PX : (r + 1) * TILE_PX, c * TILE_PX : (c + 1) * TILE_PX] = _tile(
            rng, part.color, part.pattern, part.bright
        )
        uv = TILE_MARGIN + (1 - 2 * TILE_MARGIN) * _box_uv(part.mesh)  # within the tile
        # Atlas uv: origin at the image's bottom-left (glTF/trimesh flip v on load).
        u = (c + uv[..., 0]) / ATLAS_GRID
        v = 1.0 - (r + 1 - uv[..., 1]) / ATLAS_GRID
        verts.append(part.mesh.triangles.reshape(-1, 3))
        uvs.append(np.stack([u, v], -1).reshape(-1, 2))
    vertices = np.concatenate(verts)
    faces = np.arange(len(vertices)).reshape(-1, 3)
    from PIL import Image

    visual = trimesh.visual.TextureVisuals(uv=np.concatenate(uvs), image=Image.fromarray(atlas))
    return trimesh.Trimesh(vertices, faces, visual=visual, process=False)


def canonical_transform(bounds: np.ndarray) -> np.ndarray:
    """(4, 4) similarity that centres a bounding box and scales its longest side to 2.

    Args:
        bounds: (2, 3) min and max corners.
    """
    lo, hi = np.asarray(bounds, dtype=np.float64)
    s = 2.0 / float(np.max(hi - lo))
    T = np.eye(4)
    T[:3, :3] *= s
    T[:3, 3] = -s * (lo + hi) / 2
    return T


def make_instance(category: str, rng: np.random.Generator) -> Instance:
    """A random procedural instance of ``category`` in the canonical object frame.

    Args:
        category: one of :data:`CATEGORIES`.
        rng: source of all randomness (shape, optional parts, colours, textures).
    Returns:
        an :class:`Instance` with ``len(LANDMARK_NAMES[category])`` landmarks.
    """
    if category not in _BUILDERS:
        raise ValueError(f"unknown category {category!r}; choose from {list(CATEGORIES)}")
    parts, landmarks = _BUILDERS[category](rng)
    mesh = _assemble(parts, rng)
    T = canonical_transform(mesh.bounds)
    mesh.apply_transform(T)
    landmarks = trimesh.transformations.transform_points(landmarks, T)
    return Instance(mesh, landmarks, LANDMARK_NAMES[category], f"procedural:{category}")


# ----------------------------------------------------------------------------- mesh files


def discover_mesh_files(root: str | os.PathLike) -> list[Path]:
    """Mesh files under ``root`` (recursive), sorted.

    In a ShapeNet-style tree (``<id>/models/model_normalized.obj``) only the
    normalized model of each object is taken, not its other files.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"--meshes {root}: not a directory")
    shapenet = sorted(root.rglob("models/model_normalized.obj"))
    if shapenet:
        return shapenet
    return sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)


def is_shapenet_file(path: str | os.PathLike) -> bool:
    """True for ShapeNet v2's ``models/model_normalized.obj`` (which needs :data:`SHAPENET_TO_CANONICAL`)."""
    p = Path(path)
    return p.name == "model_normalized.obj" and p.parent.name == "models"


def load_mesh_file(path: str | os.PathLike, rotation: np.ndarray | None = None) -> Instance:
    """Load one mesh file as an instance normalized to the canonical frame size.

    All geometry of the file (a scene's nodes with their transforms) is merged into
    one mesh; visuals are kept where trimesh can merge them. The mesh is rotated by
    ``rotation`` (default: :data:`SHAPENET_TO_CANONICAL` for ShapeNet files, identity
    otherwise, i.e. files are assumed to be authored +x front, +z up), then centred
    and scaled so its longest bounding-box side is 2.

    Raises:
        ValueError: naming the file when it cannot be read or holds no triangles.
    """
    path = Path(path)
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for bad files
        raise ValueError(f"{path}: not a loadable mesh ({type(e).__name__}: {e})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{path}: contains no triangles")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ValueError(f"{path}: has non-finite vertex coordinates")
    used = np.unique(mesh.faces)
    extent = np.ptp(mesh.vertices[used], axis=0)
    if float(extent.max()) <= 0:
        raise ValueError(f"{path}: is degenerate (zero extent)")
    R = rotation if rotation is not None else (SHAPENET_TO_CANONICAL if is_shapenet_file(path) else np.eye(3))
    T = np.eye(4)
    T[:3, :3] = R
    mesh.apply_transform(T)
    mesh.apply_transform(canonical_transform(np.stack([mesh.vertices[used].min(0), mesh.vertices[used].max(0)])))
    return Instance(mesh, None, (), str(path))
