"""Offscreen rendering with pyrender (EGL): one instance at a time, OpenCV cameras.

Colour, coverage (alpha) and depth of a trimesh seen by a pinhole camera given as
OpenCV ``cam_from_world`` and K (docs/conventions.md); the conversion to OpenGL's
camera is :func:`gl_camera_pose`, the half-pixel shift of pyrender's intrinsics is in
:class:`Renderer`.
"""

from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # headless; must precede any OpenGL import

import contextlib
import math
from typing import NamedTuple

import numpy as np

from . import config as kpn_config
from .geometry import invert_rigid, project, transform_points
from .shapes import Instance


def gl_camera_pose(cam_from_world: np.ndarray) -> np.ndarray:
    """pyrender/OpenGL camera node pose (world_from_cam, camera looking down -z, y up).

    Args:
        cam_from_world: (4, 4) OpenCV extrinsics.
    Returns:
        (4, 4) world_from_cam_gl = inv(cam_from_world) @ diag(1, -1, -1, 1).
    """
    return invert_rigid(np.asarray(cam_from_world)) @ np.diag([1.0, -1.0, -1.0, 1.0])


def _light_pose(direction: np.ndarray) -> np.ndarray:
    """Pose of a pyrender directional light shining along ``direction`` (its -z axis)."""
    z = -direction / np.linalg.norm(direction)
    helper = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], -1)
    return pose


class Material(NamedTuple):
    """Surface parameters applied to a whole instance (domain randomisation of materials).

    ``tint`` multiplies the texture or vertex colours (RGB in [0, 1]); ``roughness`` and
    ``metallic`` are glTF metallic-roughness factors.
    """

    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    roughness: float = 0.7
    metallic: float = 0.0


class Lights(NamedTuple):
    """The lights of a scene: ambient plus a key light and a light from above.

    ``key_direction`` is the direction the key light shines along (world frame, unit);
    intensities are pyrender's; colours are RGB multipliers in [0, 1].
    """

    ambient: tuple[float, float, float]
    key_direction: tuple[float, float, float]
    key_intensity: float
    key_colour: tuple[float, float, float]
    top_intensity: float
    top_colour: tuple[float, float, float]


def draw_lights(
    rng: np.random.Generator,
    elevation_deg: tuple[float, float] = (35.0, 75.0),
    intensity: tuple[float, float] = (1.0, 1.0),
    colour: float = 0.0,
    ambient: tuple[float, float] = (0.25, 0.4),
) -> Lights:
    """Random lights: ambient U(ambient), a key light from a random azimuth at an elevation
    U(elevation_deg), key intensity U(2.5, 3.5) and top light U(1.0, 1.8), both times
    U(intensity); colours are white tinted by up to ``colour`` per channel (the brightest
    channel stays 1). With the defaults this is the renderer's original light model.
    """
    amb = rng.uniform(*ambient)
    az, el = rng.uniform(0, 2 * math.pi), math.radians(rng.uniform(*elevation_deg))
    key = -np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    key_i, top_i = rng.uniform(2.5, 3.5), rng.uniform(1.0, 1.8)
    gain = rng.uniform(*intensity)

    def tint() -> tuple[float, float, float]:
        c = 1.0 - rng.uniform(0.0, colour, 3) if colour > 0 else np.ones(3)
        return tuple(float(x) for x in c / c.max())

    key_c, top_c, amb_c = tint(), tint(), tint()
    return Lights(
        tuple(float(amb * c) for c in amb_c),
        tuple(float(x) for x in key),
        float(key_i * gain),
        key_c,
        float(top_i * gain),
        top_c,
    )


def pyrender_mesh(mesh, material: Material | None = None):
    """A pyrender Mesh of a trimesh, flat-shaded, with its texture or colours.

    Vertices are duplicated per face with the face normal (flat shading: robust to
    files with missing or inconsistent normals); one-sided only for our own closed,
    outward-oriented procedural meshes, double-sided for files. ``material`` tints the
    colours and sets roughness/metallic (default: untinted, roughness 0.7, metallic 0).
    """
    m = material or Material()
    import pyrender
    import trimesh

    tri = mesh.vertices[mesh.faces].reshape(-1, 3)
    normals = np.repeat(mesh.face_normals, 3, axis=0)
    visual = mesh.visual
    image = None
    if (
        isinstance(visual, trimesh.visual.TextureVisuals)
        and visual.uv is not None
        and len(visual.uv) == len(mesh.vertices)
    ):
        mat = visual.material
        image = getattr(mat, "image", None) or getattr(mat, "baseColorTexture", None)
    procedural = mesh.metadata.get("kpn_procedural", False)
    if image is not None:
        tex = pyrender.Texture(source=np.asarray(image.convert("RGB")), source_channels="RGB")
        material = pyrender.MetallicRoughnessMaterial(
            baseColorTexture=tex,
            baseColorFactor=[*m.tint, 1.0],
            metallicFactor=m.metallic,
            roughnessFactor=m.roughness,
            doubleSided=not procedural,
        )
        prim = pyrender.Primitive(
            positions=tri, normals=normals, texcoord_0=visual.uv[mesh.faces].reshape(-1, 2), material=material
        )
    else:
        colors = None
        with contextlib.suppress(Exception):  # visuals trimesh cannot turn into colours: render grey
            colors = np.repeat(np.asarray(visual.face_colors)[:, :3], 3, axis=0).astype(np.float32) / 255.0
        base = 1.0 if colors is not None else 0.6
        material = pyrender.MetallicRoughnessMaterial(
            baseColorFactor=[*(base * t for t in m.tint), 1.0],
            metallicFactor=m.metallic,
            roughnessFactor=m.roughness,
            doubleSided=True,
        )
        prim = pyrender.Primitive(positions=tri, normals=normals, color_0=colors, material=material)
    return pyrender.Mesh(primitives=[prim])


class Rendering(NamedTuple):
    """One rendered view (or a stack of them, with a leading V axis).

    pyrender draws into a 4x multisampled buffer: colour and alpha are averaged over
    the 4 samples of a pixel (anti-aliased edges), depth is copied from one sample.

    Attributes:
        rgb: (H, W, 3) uint8 object colour premultiplied by coverage (black where empty).
        alpha: (H, W) uint8 coverage of the pixel by the object, 0-255.
        depth: (H, W) float32 camera-frame z, 0 where empty; sampled at MSAA sample 0,
            which sits at DEPTH_SAMPLE_OFFSET from the pixel centre.
    """

    rgb: np.ndarray
    alpha: np.ndarray
    depth: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool silhouette: pixels at least half covered (their centre, for straight edges)."""
        return self.alpha >= 128


# Where the depth value of a pixel is measured, in pixels (du, dv) from its centre:
# sample 0 of the standard 4x MSAA pattern (measured on Mesa llvmpipe; tests check it).
DEPTH_SAMPLE_OFFSET = (-0.125, 0.375)


class Renderer:
    """An offscreen EGL renderer of one instance at a time (one per process).

    Usage::

        r = Renderer(128, K)                # or Renderer((480, 640), K): (H, W)
        r.set_instance(instance, rng)   # lights drawn from rng
        view = r.render(cam_from_world)   # a Rendering
    """

    def __init__(
        self, size: int | tuple[int, int], K: np.ndarray, distance: float = kpn_config.DEFAULT_CAMERA_DISTANCE
    ):
        """
        Args:
            size: image side, or (H, W) for non-square images.
            K: (3, 3) intrinsics in pixels of that image (OpenCV pixel-centre convention).
            distance: typical camera distance; sets the near/far planes around the object.
        """
        import pyrender

        self.height, self.width = (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))
        self.K = np.asarray(K, dtype=np.float64)
        # pyrender's intrinsics put pixel *edges* at integers (OpenGL window
        # coordinates); ours put pixel centres there, hence the half-pixel shift.
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2] + 0.5, self.K[1, 2] + 0.5
        self.camera = pyrender.IntrinsicsCamera(fx, fy, cx, cy, znear=max(0.05, distance - 2.5), zfar=distance + 3.0)
        self._flags = pyrender.RenderFlags.RGBA
        self._renderer = pyrender.OffscreenRenderer(self.width, self.height)
        self._scene = None
        self._cam_node = None

    def set_instance(self, instance: Instance, rng: np.random.Generator, material: Material | None = None) -> None:
        """Build the scene of ``instance`` with lights drawn from ``rng`` (:func:`draw_lights` defaults)."""
        import pyrender

        scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=np.zeros(3))
        scene.add(pyrender_mesh(instance.mesh, material))
        self._cam_node = scene.add(self.camera, pose=np.eye(4))
        self._scene = scene
        self._light_nodes: list = []
        self.set_lights(draw_lights(rng))

    def set_lights(self, lights: Lights) -> None:
        """Replace the scene's lights (e.g. new ones for every pair)."""
        import pyrender

        if self._scene is None:
            raise RuntimeError("Renderer.set_lights called before set_instance")
        for node in self._light_nodes:
            self._scene.remove_node(node)
        self._scene.ambient_light = np.asarray(lights.ambient, dtype=np.float64)
        key = pyrender.DirectionalLight(color=np.asarray(lights.key_colour), intensity=lights.key_intensity)
        top = pyrender.DirectionalLight(color=np.asarray(lights.top_colour), intensity=lights.top_intensity)
        self._light_nodes = [
            self._scene.add(key, pose=_light_pose(np.asarray(lights.key_direction))),
            self._scene.add(top, pose=_light_pose(np.array([0.0, 0.0, -1.0]))),
        ]

    def render(self, cam_from_world: np.ndarray, K: np.ndarray | None = None) -> Rendering:
        """Render the current instance seen by the OpenCV camera ``cam_from_world`` (4, 4).

        ``K`` (3, 3), if given, replaces the renderer's intrinsics from this view on (the
        image size stays); near and far planes follow the camera's distance to the origin.
        """
        if self._scene is None:
            raise RuntimeError("Renderer.render called before set_instance")
        if K is not None:
            K = np.asarray(K, dtype=np.float64)
            self.camera.fx, self.camera.fy = K[0, 0], K[1, 1]
            self.camera.cx, self.camera.cy = K[0, 2] + 0.5, K[1, 2] + 0.5
            self.K = K
        d = float(np.linalg.norm(np.asarray(cam_from_world)[:3, 3]))
        self.camera.znear, self.camera.zfar = max(0.05, d - 2.5), d + 3.0
        self._scene.set_pose(self._cam_node, gl_camera_pose(cam_from_world))
        rgba, depth = self._renderer.render(self._scene, flags=self._flags)
        return Rendering(rgba[..., :3], rgba[..., 3], depth)

    def close(self) -> None:
        self._renderer.delete()


def render_views(
    instance: Instance, cams: np.ndarray, K: np.ndarray, size: int | tuple[int, int], seed: int = 0
) -> Rendering:
    """Render an instance from several cameras (for tests and tools).

    Args:
        instance: what to render.
        cams: (V, 4, 4) cam_from_world.
        K: (3, 3) intrinsics of the image.
        size: image side, or (H, W).
        seed: draws the lights.
    Returns:
        a :class:`Rendering` of stacked arrays with a leading V axis.
    """
    r = Renderer(size, K, float(np.median(np.linalg.norm(cams[:, :3, 3], axis=-1))))
    try:
        r.set_instance(instance, np.random.default_rng(seed))
        out = [r.render(T) for T in cams]
    finally:
        r.close()
    return Rendering(*(np.stack(x) for x in zip(*out, strict=True)))


def landmark_visibility(
    landmarks: np.ndarray, cam_from_world: np.ndarray, K: np.ndarray, depth: np.ndarray, tol: float = 0.04
) -> np.ndarray:
    """Which landmarks are seen: in the image and not hidden behind the rendered surface.

    A landmark counts as visible when some rendered depth in its 3x3 pixel
    neighbourhood lies within ``tol`` (object units) of its own depth; the
    neighbourhood tolerates landmarks on silhouette edges and corners.

    Args:
        landmarks: (L, 3) object frame.
        cam_from_world: (4, 4).
        K: (3, 3).
        depth: (H, W) rendered z, 0 = background.
    Returns:
        (L,) bool.
    """
    p = transform_points(np.asarray(cam_from_world), np.asarray(landmarks))
    z = p[:, 2]
    uv = project(p, np.asarray(K))  # points behind the camera are not inside (below)
    h, w = depth.shape
    c, r = np.round(uv).astype(np.int64).T  # (L,) pixel of each landmark
    inside = (z > 0) & (c >= 0) & (c < w) & (r >= 0) & (r < h)
    padded = np.pad(depth, 1)  # zeros = background around the border
    offsets = np.array([(dr, dc) for dr in (0, 1, 2) for dc in (0, 1, 2)])
    rows = np.clip(r, 0, h - 1)[:, None] + offsets[:, 0]
    cols = np.clip(c, 0, w - 1)[:, None] + offsets[:, 1]
    win = padded[rows, cols]  # (L, 9) rendered depths around each landmark
    on = win > 0
    near = np.where(on, np.abs(win - z[:, None]) < tol, False).any(1)
    in_front = np.where(on, z[:, None] < win, True).all(1)  # nearer than every surface around it
    return inside & on.any(1) & (near | in_front)
