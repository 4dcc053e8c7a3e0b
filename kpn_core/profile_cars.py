"""Car meshes built differently from kpn_core.shapes: extruded side silhouettes of real body types.

An evaluation set of "cars the generator did not make" (issue 14): each body is the
side-view silhouette of a real car type (saloon, hatchback, SUV, pickup, van, coupe;
in metres, traced from typical dimensions), split at the belt line; the lower part is
extruded to the full width in the body colour, the upper part (glass house) to 85% of
it in glass colour with a body-coloured roof. Wheels are cylinders standing out of
the body sides, lamps small boxes on the front and rear faces. The landmarks are the
twelve car landmarks of ``kpn_core.shapes.LANDMARK_NAMES["car"]``, at the same kind
of places (wheel hub on the outer face, lamp centres, roof corners).

:func:`write_profile_cars` writes them as PLY files (face colours) with a
``NAME.landmarks.json`` beside each, which ``kpn render --meshes`` reads.
Coordinates: +x front, +y the car's left, +z up (the canonical axes; the renderer
centres and scales the file to longest side 2 and moves the landmarks with it).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .shapes import LANDMARK_NAMES


@dataclass(frozen=True)
class BodyType:
    """One car silhouette: (x, z) outline in metres from the rear bottom, counter-clockwise."""

    name: str
    outline: tuple[tuple[float, float], ...]
    width: float
    belt: float  # height of the belt line (bottom of the windows)
    wheels: tuple[float, float]  # x of the rear and front axles
    wheel_radius: float


BODY_TYPES: tuple[BodyType, ...] = (
    BodyType(
        "saloon",
        (
            (0.05, 0.30),
            (4.75, 0.30),
            (4.80, 0.62),
            (4.55, 0.80),
            (3.35, 0.95),
            (2.70, 1.42),
            (1.45, 1.42),
            (0.70, 1.00),
            (0.00, 0.95),
            (0.00, 0.55),
        ),
        1.85,
        0.95,
        (1.00, 3.85),
        0.33,
    ),
    BodyType(
        "hatchback",
        (
            (0.05, 0.30),
            (4.05, 0.30),
            (4.10, 0.60),
            (3.85, 0.80),
            (3.00, 0.95),
            (2.35, 1.45),
            (0.55, 1.45),
            (0.05, 1.05),
            (0.00, 0.55),
        ),
        1.75,
        0.95,
        (0.75, 3.35),
        0.31,
    ),
    BodyType(
        "suv",
        (
            (0.00, 0.40),
            (4.70, 0.40),
            (4.72, 0.85),
            (4.35, 1.05),
            (3.50, 1.15),
            (2.95, 1.72),
            (0.35, 1.75),
            (0.02, 1.35),
        ),
        1.90,
        1.15,
        (0.95, 3.75),
        0.38,
    ),
    BodyType(
        "pickup",
        (
            (0.00, 0.45),
            (5.30, 0.45),
            (5.32, 0.90),
            (4.90, 1.10),
            (4.00, 1.15),
            (3.55, 1.80),
            (2.35, 1.82),
            (2.25, 1.15),
            (0.00, 1.15),
        ),
        2.00,
        1.15,
        (1.00, 4.30),
        0.40,
    ),
    BodyType(
        "van",
        ((0.00, 0.35), (5.00, 0.35), (5.02, 0.80), (4.70, 1.05), (4.10, 1.90), (0.10, 1.95), (0.00, 1.60)),
        2.00,
        1.05,
        (0.90, 4.00),
        0.34,
    ),
    BodyType(
        "coupe",
        (
            (0.05, 0.25),
            (4.45, 0.25),
            (4.50, 0.50),
            (4.10, 0.68),
            (3.00, 0.80),
            (2.20, 1.22),
            (1.30, 1.22),
            (0.40, 0.88),
            (0.00, 0.80),
            (0.00, 0.50),
        ),
        1.85,
        0.80,
        (0.95, 3.60),
        0.33,
    ),
)


# ----------------------------------------------------------------------------- polygons


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z of the cross product of 2D vectors (..., 2)."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def simplify(poly: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    """Drop repeated and collinear vertices of an (n, 2) polygon."""
    pts = [p for k, p in enumerate(poly) if np.linalg.norm(p - poly[k - 1]) > eps]
    changed = True
    while changed and len(pts) > 3:
        changed = False
        for k in range(len(pts)):
            a, b, c = pts[k - 1], pts[k], pts[(k + 1) % len(pts)]
            if abs(_cross(b - a, c - b)) <= eps:
                pts.pop(k)
                changed = True
                break
    return np.array(pts)


def triangulate(poly: np.ndarray) -> np.ndarray:
    """(n - 2, 3) indices of an ear-clipping triangulation of a simple polygon (n, 2), CCW triangles."""
    idx = list(range(len(poly)))
    if _area(poly) < 0:
        idx.reverse()
    tris = []

    def inside(p, a, b, c) -> bool:
        d1 = _cross(b - a, p - a)
        d2 = _cross(c - b, p - b)
        d3 = _cross(a - c, p - c)
        return d1 >= -1e-12 and d2 >= -1e-12 and d3 >= -1e-12

    guard = 0
    while len(idx) > 3 and guard < 10_000:
        guard += 1
        for k in range(len(idx)):
            i0, i1, i2 = idx[k - 1], idx[k], idx[(k + 1) % len(idx)]
            a, b, c = poly[i0], poly[i1], poly[i2]
            if _cross(b - a, c - b) <= 1e-12:  # reflex or degenerate corner
                continue
            if any(inside(poly[j], a, b, c) for j in idx if j not in (i0, i1, i2)):
                continue
            tris.append((i0, i1, i2))
            idx.pop(k)
            break
        else:
            raise ValueError("polygon is not simple (no ear found)")
    tris.append(tuple(idx))
    return np.array(tris)


def clip_below(poly: np.ndarray, z: float, keep_below: bool) -> np.ndarray:
    """Sutherland-Hodgman clip of an (n, 2) (x, z) polygon by the line z = const."""
    out = []
    for k in range(len(poly)):
        p, q = poly[k], poly[(k + 1) % len(poly)]
        p_in = (p[1] <= z) if keep_below else (p[1] >= z)
        q_in = (q[1] <= z) if keep_below else (q[1] >= z)
        if p_in:
            out.append(p)
        if p_in != q_in:
            t = (z - p[1]) / (q[1] - p[1])
            out.append(p + t * (q - p))
    return np.array(out)


def extrude(poly: np.ndarray, y0: float, y1: float) -> tuple[np.ndarray, np.ndarray]:
    """A closed prism: the (x, z) polygon extruded from y = y0 to y = y1 (y0 < y1); faces wound outward.

    Seen from -y, x points right and z up, so a counter-clockwise outline has its
    normal along -y: that is the cap at y0; the cap at y1 and the sides follow.
    """
    poly = simplify(poly)
    if _area(poly) < 0:
        poly = poly[::-1]
    n = len(poly)
    v = np.concatenate([np.c_[poly[:, 0], np.full(n, y0), poly[:, 1]], np.c_[poly[:, 0], np.full(n, y1), poly[:, 1]]])
    tri = triangulate(poly)
    faces = [tri, tri[:, ::-1] + n]
    for k in range(n):
        a, b = k, (k + 1) % n
        faces.append(np.array([[a, b + n, b], [a, a + n, b + n]]))
    return v, np.concatenate(faces)


def _x_extent_at(poly: np.ndarray, z: float) -> tuple[float, float]:
    """(min x, max x) of the outline at height z."""
    xs = []
    for k in range(len(poly)):
        p, q = poly[k], poly[(k + 1) % len(poly)]
        if (p[1] - z) * (q[1] - z) <= 0 and p[1] != q[1]:
            xs.append(p[0] + (z - p[1]) / (q[1] - p[1]) * (q[0] - p[0]))
    return min(xs), max(xs)


# ----------------------------------------------------------------------------- cars


def profile_car(body: BodyType, colour: tuple[int, int, int]):
    """(trimesh.Trimesh with face colours, (12, 3) landmarks in metres) of one body type."""
    import trimesh

    poly = np.array(body.outline, dtype=np.float64)
    W = body.width
    parts, colours = [], []

    def add(v, f, rgb):
        parts.append(trimesh.Trimesh(v, f, process=False))
        colours.append(np.tile([*rgb, 255], (len(f), 1)))

    lower = clip_below(poly, body.belt, keep_below=True)
    upper = clip_below(poly, body.belt, keep_below=False)
    add(*extrude(lower, -W / 2, W / 2), colour)
    v, f = extrude(upper, -0.425 * W, 0.425 * W)
    glass = (40, 50, 60)
    nz = np.cross(v[f][:, 1] - v[f][:, 0], v[f][:, 2] - v[f][:, 0])
    nz = nz[:, 2] / np.linalg.norm(nz, axis=1)
    parts.append(trimesh.Trimesh(v, f, process=False))
    colours.append(np.array([[*(colour if z > 0.7 else glass), 255] for z in nz]))  # roof panel in body colour
    r = body.wheel_radius
    landmarks = {}
    for side, sgn in (("left", 1.0), ("right", -1.0)):
        for end, x in (("rear", body.wheels[0]), ("front", body.wheels[1])):
            tyre = trimesh.creation.cylinder(radius=r, height=0.26, sections=24)
            tyre.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
            y_out = sgn * (W / 2 + 0.03)
            tyre.apply_translation([x, y_out - sgn * 0.13, r])
            add(tyre.vertices, tyre.faces, (25, 25, 25))
            hub = trimesh.creation.cylinder(radius=0.55 * r, height=0.02, sections=16)
            hub.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
            hub.apply_translation([x, y_out, r])
            add(hub.vertices, hub.faces, (170, 170, 175))
            landmarks[f"{end}_{side}_wheel"] = (x, y_out + sgn * 0.01, r)
        # lamps at 60% of the lower body's height, on the front and rear faces
        z_lamp = poly[:, 1].min() + 0.6 * (body.belt - poly[:, 1].min())
        x_rear, x_front = _x_extent_at(poly, z_lamp)
        for kind, x, rgb in (("headlight", x_front, (250, 250, 220)), ("taillight", x_rear, (200, 20, 20))):
            lamp = trimesh.creation.box(extents=[0.06, 0.30, 0.12])
            y = sgn * 0.36 * W
            lamp.apply_translation([x, y, z_lamp])
            add(lamp.vertices, lamp.faces, rgb)
            landmarks[f"{side}_{kind}"] = (x + (0.03 if kind == "headlight" else -0.03), y, z_lamp)
        top = poly[:, 1].max()
        roof = poly[poly[:, 1] >= top - 0.06]
        for end, x in (("front", roof[:, 0].max()), ("rear", roof[:, 0].min())):
            landmarks[f"roof_{end}_{side}"] = (x, sgn * 0.425 * W, float(roof[np.argmin(np.abs(roof[:, 0] - x)), 1]))
    mesh = trimesh.util.concatenate(parts)
    mesh.visual.face_colors = np.concatenate(colours)
    names = LANDMARK_NAMES["car"]
    return mesh, np.array([landmarks[n] for n in names], dtype=np.float64)


PALETTE = ((180, 30, 30), (30, 60, 160), (200, 200, 205), (30, 30, 35), (40, 120, 60), (220, 170, 40))


def write_profile_cars(out: str | os.PathLike, colours_per_type: int = 2) -> list[Path]:
    """Write every body type in ``colours_per_type`` colours as ``out/<type>-<k>.ply`` + ``.landmarks.json``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for t, body in enumerate(BODY_TYPES):
        for k in range(colours_per_type):
            mesh, lm = profile_car(body, PALETTE[(t + 2 * k) % len(PALETTE)])
            path = out / f"{body.name}-{k}.ply"
            mesh.export(path)
            path.with_suffix(".landmarks.json").write_text(
                json.dumps({"names": list(LANDMARK_NAMES["car"]), "points": lm.tolist()}, indent=1) + "\n"
            )
            files.append(path)
    return files
