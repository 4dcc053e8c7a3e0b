"""sfm_labels: conventions at the COLMAP boundary, gates, crops, and whole runs with exact ground truth.

The end-to-end runs use sequences whose poses are known exactly: pycolmap's own
synthetic images and a rendered textured object seen from an orbiting camera
(kpn_core.render). They are built once per session and kept small (a few seconds
of SfM each on two cores).
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from kpn_core.config import DEFAULT_CAMERA_DISTANCE
from kpn_core.data import PairDataset
from kpn_core.dataset import load_dataset
from kpn_core.geometry import ray_convergence, relative_pose
from sfm_labels import camera as C
from sfm_labels import cli, evaluate, export, gates, images, normalize, reconstruct, synthetic, views
from sfm_labels.build_config import BuildConfig

# The accuracy bar.
MAX_MEDIAN_ROT_DEG = 0.5
MIN_AUC5 = 0.9


def run_cli(args: list[str], capsys) -> tuple[int, str]:
    """Run ``sfm-labels`` in-process; returns (exit status, last stderr line)."""
    rc = cli.main([str(a) for a in args])
    err = capsys.readouterr().err.strip().splitlines()
    return rc, (err[-1] if err else "")


# ----------------------------------------------------------------------------- fixtures (built once)


@pytest.fixture(scope="session")
def colmap_seq(tmp_path_factory):
    root = tmp_path_factory.mktemp("colmap_seq")
    truth = synthetic.colmap_sequence(root / "images", num_frames=8, width=640, height=480, distortion=0.03)
    return root, truth


@pytest.fixture(scope="session")
def orbit_seq(tmp_path_factory):
    root = tmp_path_factory.mktemp("orbit_seq")
    truth = synthetic.orbit_sequence(root / "images", num_frames=12, size=320, arc_deg=150, masks_dir=root / "masks")
    return root, truth


@pytest.fixture(scope="session")
def colmap_built(colmap_seq, tmp_path_factory):
    root, truth = colmap_seq
    out = tmp_path_factory.mktemp("colmap_out") / "ds"
    rc = cli.main(["build", "--images", str(root / "images"), "--out", str(out), "--threads", "2", "--size", "64"])
    assert rc == 0
    return out, truth


@pytest.fixture(scope="session")
def orbit_built(orbit_seq, tmp_path_factory):
    root, truth = orbit_seq
    out = tmp_path_factory.mktemp("orbit_out") / "ds"
    rc = cli.main(["build", "--images", str(root / "images"), "--masks", str(root / "masks"), "--out", str(out),
                   "--threads", "2", "--size", "96", "--category", "car"])
    assert rc == 0
    return out, truth


# ----------------------------------------------------------------------------- camera conventions


@pytest.mark.parametrize("model,params", [
    ("SIMPLE_PINHOLE", [500.0, 320.0, 240.0]),
    ("PINHOLE", [500.0, 520.0, 321.0, 238.0]),
    ("SIMPLE_RADIAL", [500.0, 320.0, 240.0, -0.08]),
    ("RADIAL", [500.0, 320.0, 240.0, -0.08, 0.02]),
    ("OPENCV", [500.0, 510.0, 318.0, 242.0, -0.1, 0.03, 0.001, -0.002]),
    ("FULL_OPENCV", [500.0, 510.0, 318.0, 242.0, -0.1, 0.03, 0.001, -0.002, 0.01, 0.0, 0.0, 0.005]),
])
def test_camera_from_colmap_matches_pycolmap_projection_minus_half_pixel(model, params):
    import pycolmap

    cam = pycolmap.Camera.create_from_model_name(1, model, 500.0, 640, 480)
    cam.params = params
    ours = C.camera_from_colmap(model, 640, 480, params)
    rng = np.random.default_rng(0)
    X = np.concatenate([rng.uniform(-0.5, 0.5, (50, 2)), rng.uniform(1.0, 3.0, (50, 1))], axis=1)
    uv_colmap = np.array(cam.img_from_cam(X))
    np.testing.assert_allclose(C.project(ours, X), uv_colmap - 0.5, atol=1e-6)


def test_radial_displacement_pinhole_plausible_and_bogus():
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    pin = C.Camera("PINHOLE", 640, 480, K, np.zeros(4))
    assert C.radial_displacement(pin) == (pytest.approx(0.0, abs=1e-9), True)
    # k r^2 at the corner: r = 400 / 500 = 0.8, so k = 0.1 moves the corner by 6.4 %
    mild = C.Camera("SIMPLE_RADIAL", 640, 480, K, np.array([0.1, 0, 0, 0]))
    disp, mono = C.radial_displacement(mild)
    assert disp == pytest.approx(0.1 * 0.8**2, rel=1e-3) and mono
    # a strong negative k folds the image over (r (1 + k r^2) decreases beyond r^2 = -1/(3k))
    bogus = C.Camera("SIMPLE_RADIAL", 640, 480, K, np.array([-1.5, 0, 0, 0]))
    assert C.radial_displacement(bogus)[1] is False


def test_colmap_params_string_centres_principal_point():
    assert C.colmap_params_string("SIMPLE_RADIAL", 640, 480, 700.0) == "700,320,240,0"
    assert C.colmap_params_string("OPENCV", 640, 480, 700.0) == "700,700,320,240,0,0,0,0"


# ----------------------------------------------------------------------------- views: undistort + crop


def test_make_view_puts_points_where_K_out_projects_them():
    """Dots drawn at the *distorted* projections land at the pinhole projection with K_out."""
    K = np.array([[400.0, 0, 319.5], [0, 400.0, 239.5], [0, 0, 1]])
    cam = C.Camera("SIMPLE_RADIAL", 640, 480, K, np.array([-0.12, 0, 0, 0]))
    rng = np.random.default_rng(1)
    X = np.concatenate([rng.uniform(-0.5, 0.5, (6, 2)), np.full((6, 1), 2.0)], axis=1)
    uv = C.project(cam, X)
    img = np.zeros((480, 640, 3), np.uint8)
    for u, v in uv:
        cv2.circle(img, (int(round(u * 16)), int(round(v * 16))), 5 * 16, (255, 255, 255), -1, cv2.LINE_AA, 4)
    box = views.square_box(uv.min(0) - 20, uv.max(0) + 20, margin=0.0)
    size = 200
    out, _, K_out = views.make_view(img, cam, box, size)
    expect = (X[:, :2] / X[:, 2:]) @ K_out[:2, :2].T + K_out[:2, 2]
    grey = out[..., 0].astype(np.float64)
    for u, v in expect:  # intensity-weighted centroid of each dot
        u0, v0 = int(round(u)), int(round(v))
        patch = grey[v0 - 6 : v0 + 7, u0 - 6 : u0 + 7]
        yy, xx = np.mgrid[v0 - 6 : v0 + 7, u0 - 6 : u0 + 7]
        c = np.array([(xx * patch).sum(), (yy * patch).sum()]) / patch.sum()
        assert np.linalg.norm(c - [u, v]) < 0.3


def test_crop_K_is_crop_then_scale():
    K = np.array([[400.0, 0, 319.5], [0, 410.0, 239.5], [0, 0, 1]])
    box = views.Box(100.0, 50.0, 200.0)
    Kc = views.crop_K(K, box, 100)
    s = 100 / 200
    # pixel centres: u' + 0.5 = s (u - x0 + 0.5)
    assert Kc[0, 0] == pytest.approx(400 * s) and Kc[1, 1] == pytest.approx(410 * s)
    assert Kc[0, 2] == pytest.approx(s * (319.5 - 100 + 0.5) - 0.5)
    assert Kc[1, 2] == pytest.approx(s * (239.5 - 50 + 0.5) - 0.5)


def test_mask_box_bounds_the_mask():
    mask = np.zeros((100, 120), bool)
    mask[20:41, 30:71] = True  # rows 20..40, columns 30..70
    cam = C.Camera("PINHOLE", 120, 100, np.array([[100.0, 0, 59.5], [0, 100.0, 49.5], [0, 0, 1]]), np.zeros(4))
    box = views.mask_box(mask, cam, margin=0.0)
    assert box.side == pytest.approx(41.0)  # the wider side, in pixels
    assert box.x0 == pytest.approx(30.0) and box.y0 == pytest.approx(10.0)  # centre (50, 30), half side 20.5
    assert views.mask_box(np.zeros((10, 10), bool), cam) is None


# ----------------------------------------------------------------------------- normalization


def test_similarity_keeps_projections_and_sets_the_camera_distance():
    rng = np.random.default_rng(2)
    R = Rotation.random(5, random_state=3).as_matrix()
    t = rng.normal(size=(5, 3)) + [0, 0, 6]
    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, t
    X = rng.normal(size=(20, 3))
    sim = normalize.Similarity(2.5, Rotation.random(random_state=4).as_matrix(), np.array([0.3, -0.2, 0.1]))
    T2, X2 = sim.apply_poses(T), sim.apply_points(X)
    for k in range(5):
        a = X @ T[k, :3, :3].T + T[k, :3, 3]
        b = X2 @ T2[k, :3, :3].T + T2[k, :3, 3]
        np.testing.assert_allclose(a[:, :2] / a[:, 2:], b[:, :2] / b[:, 2:], atol=1e-12)
        np.testing.assert_allclose(b, 2.5 * a, atol=1e-12)  # camera frames scale with the world


def test_ray_convergence_finds_the_common_point():
    target = np.array([1.0, -2.0, 0.5])
    centers = np.random.default_rng(5).normal(size=(6, 3)) * 5
    d = target - centers
    point, cond = ray_convergence(centers, d / np.linalg.norm(d, axis=1, keepdims=True))
    np.testing.assert_allclose(point, target, atol=1e-9)
    assert cond > 0.05
    same = np.tile([[0.0, 0.0, 1.0]], (4, 1))
    assert ray_convergence(centers[:4], same)[1] < 1e-9  # parallel axes: ill-posed


# ----------------------------------------------------------------------------- metrics, pairs, gates


def test_pose_auc_closed_forms():
    assert evaluate.pose_auc(np.zeros(10), 5.0) == pytest.approx(1.0)
    assert evaluate.pose_auc(np.full(10, 180.0), 5.0) == pytest.approx(0.0)
    # errors spread uniformly on [0, 10]: recall(e) = e / 10, area on [0, 5] is 1.25 -> 0.25
    assert evaluate.pose_auc(np.linspace(0, 10, 100001), 5.0) == pytest.approx(0.25, abs=1e-4)


def test_relative_pose_errors_ignore_similarity_and_count_missing():
    R = Rotation.random(4, random_state=6).as_matrix()
    T = np.tile(np.eye(4), (4, 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, np.random.default_rng(7).normal(size=(4, 3))
    truth = {f"v{k}": T[k] for k in range(4)}
    sim = normalize.Similarity(3.0, Rotation.random(random_state=8).as_matrix(), np.array([1.0, 2.0, 3.0]))
    est_T = sim.apply_poses(T)
    est = {f"v{k}": est_T[k] for k in range(3)}  # v3 missing
    rot, trans = evaluate.relative_pose_errors(est, truth)
    assert len(rot) == 6
    all_pairs = [(a, b) for a in sorted(truth) for b in sorted(truth) if a < b]
    missing = [i for i, (a, b) in enumerate(all_pairs) if "v3" in (a, b)]
    assert np.all(rot[missing] == 180) and np.all(trans[missing] == 180)
    keep = np.setdiff1d(np.arange(6), missing)
    assert np.all(rot[keep] < 1e-5) and np.all(trans[keep] < 1e-5)


def test_select_pairs_modes():
    names = list("abcde")
    assert len(export.select_pairs(names, "all")) == 10
    assert export.select_pairs(names, "sequential") == [("a", "b"), ("b", "c"), ("c", "d"), ("d", "e")]
    assert len(export.select_pairs(names, 2)) == 7
    with pytest.raises(ValueError, match="--pairs"):
        export.parse_pairs("zero")


def test_gate_override_parses_and_rejects():
    g = gates.GateConfig().override(["min_registered_fraction=0.4", "min-covisible=10"])
    assert g.min_registered_fraction == 0.4 and g.min_covisible == 10
    with pytest.raises(ValueError, match="nonsense"):
        gates.GateConfig().override(["nonsense=1"])
    with pytest.raises(ValueError, match="not a valid int"):
        gates.GateConfig().override(["min_covisible=many"])


def test_rotation_spread_matches_scipy():
    R = Rotation.from_euler("z", [[0], [10], [25]], degrees=True).as_matrix()
    T = np.tile(np.eye(4), (3, 1, 1))
    T[:, :3, :3] = R
    assert gates.rotation_spread_deg(T) == pytest.approx(25.0)


def _toy_model(centers: np.ndarray, focal: float = 500.0, k: float = 0.0) -> reconstruct.SparseModel:
    """Cameras at ``centers`` looking at the origin, 200 points near it, exact observations."""
    from kpn_core.geometry import look_at

    e = torch.from_numpy(centers)
    T = look_at(e, torch.zeros_like(e), torch.tensor([0.0, 0.0, 1.0], dtype=e.dtype).expand_as(e)).numpy()
    K = np.array([[focal, 0, 319.5], [0, focal, 239.5], [0, 0, 1]])
    cam = C.Camera("SIMPLE_RADIAL", 640, 480, K, np.array([k, 0, 0, 0]))
    X = np.random.default_rng(12).uniform(-1, 1, (200, 3))
    names = [f"{i}.png" for i in range(len(T))]
    obs_uv = {n: C.project(cam, X @ T[i, :3, :3].T + T[i, :3, 3]) for i, n in enumerate(names)}
    obs_point = {n: np.arange(len(X)) for n in names}
    return reconstruct.SparseModel(cam, names, T, X, np.full(len(X), len(T)), np.full(len(X), 0.4), obs_uv, obs_point)


def test_model_gates_pass_an_orbit_and_name_what_is_wrong_otherwise():
    az = np.radians(np.arange(6) * 20.0)
    orbit = 7.0 * np.stack([np.cos(az), np.sin(az), np.full(6, 0.4)], 1)
    cfg = gates.GateConfig()
    assert not gates.failed(gates.model_gates(_toy_model(orbit), 6, cfg))
    bad = {g.name: g for g in gates.failed(gates.model_gates(_toy_model(orbit, focal=100.0), 13, cfg))}
    assert set(bad) == {"focal_ratio", "registered_fraction"}
    assert "implausible focal length 100 px" in bad["focal_ratio"].reason
    assert [g.name for g in gates.failed(gates.model_gates(_toy_model(orbit, k=-1.5), 6, cfg))] == ["distortion"]
    shaking = orbit[:1] + np.random.default_rng(13).normal(scale=0.01, size=(6, 3))  # one spot, tiny motion
    bad = {g.name for g in gates.failed(gates.model_gates(_toy_model(shaking), 6, cfg))}
    assert bad == {"baseline_ratio", "rotation_spread_deg"}
    assert gates.covisible_points(_toy_model(orbit), "0.png", "5.png") == 200


def test_cli_defaults_equal_the_library_defaults():
    parser = cli.build_parser()
    args = parser.parse_args(["build", "--images", "x", "--out", "y"])
    cfg = cli.config_from_args(args)
    default = BuildConfig(out=Path("y"), images=Path("x"))
    assert cfg == default


# ----------------------------------------------------------------------------- input stage


def test_stage_images_skips_unreadable_and_rescales_same_aspect(tmp_path, caplog):
    src = tmp_path / "in"
    src.mkdir()
    rng = np.random.default_rng(9)
    cv2.imwrite(str(src / "a.png"), rng.integers(0, 255, (120, 160, 3), dtype=np.uint8))
    cv2.imwrite(str(src / "b.png"), rng.integers(0, 255, (120, 160, 3), dtype=np.uint8))
    cv2.imwrite(str(src / "c.png"), rng.integers(0, 255, (240, 320, 3), dtype=np.uint8))  # same camera, 2x
    (src / "notes.txt").write_text("hello")
    (src / "broken.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    staged = images.stage_images(src, tmp_path / "staged", max_image_size=100)
    assert staged.names == ["a.png", "b.png", "c.png"]
    assert staged.size == (75, 100)
    assert all(cv2.imread(str(staged.image_dir / n)).shape[:2] == (75, 100) for n in staged.names)
    assert {s["file"] for s in staged.skipped} == {"notes.txt", "broken.jpg"}
    assert "broken.jpg" in caplog.text


def test_exif_focal_prior_in_pixels(tmp_path):
    from PIL import Image

    exif = Image.Exif()
    exif.get_ifd(0x8769)[0xA405] = 27  # FocalLengthIn35mmFilm: a typical phone main camera
    Image.fromarray(np.zeros((30, 40, 3), np.uint8)).save(tmp_path / "a.jpg", exif=exif)
    assert images.exif_focal_px(tmp_path / "a.jpg", 4000) == pytest.approx(27 / 36 * 4000)
    cv2.imwrite(str(tmp_path / "b.png"), np.zeros((30, 40, 3), np.uint8))
    assert images.exif_focal_px(tmp_path / "b.png", 40) is None


def test_stage_images_refuses_another_aspect_ratio_naming_it(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    rng = np.random.default_rng(11)
    for name, shape in [("a.png", (120, 160)), ("b.png", (120, 160)), ("rotated.png", (160, 120))]:
        cv2.imwrite(str(src / name), rng.integers(0, 255, shape + (3,), dtype=np.uint8))
    with pytest.raises(images.InputError, match="rotated.png"):
        images.stage_images(src, tmp_path / "staged")


def test_stage_images_needs_a_mask_per_image(tmp_path):
    src, masks = tmp_path / "in", tmp_path / "masks"
    src.mkdir(), masks.mkdir()
    for n in ("a", "b"):
        cv2.imwrite(
            str(src / f"{n}.png"), np.random.default_rng(0).integers(0, 255, (40, 40, 3), dtype=np.uint8) + (n == "b")
        )
    cv2.imwrite(str(masks / "a_mask.png"), np.full((40, 40), 255, np.uint8))
    with pytest.raises(images.InputError, match="no mask for image 'b'"):
        images.stage_images(src, tmp_path / "staged", masks_dir=masks)


@pytest.fixture(scope="session")
def orbit_video(orbit_seq, tmp_path_factory):
    """The orbit's frames as an MJPG video (frame k = frame_{k:03d}.png)."""
    root, _ = orbit_seq
    video = tmp_path_factory.mktemp("video") / "clip.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (320, 320))
    for k in range(12):
        w.write(cv2.imread(str(root / "images" / f"frame_{k:03d}.png")))
    w.release()
    return video


@pytest.mark.slow
def test_stage_video_every_nth_frame(orbit_video, tmp_path):
    video = orbit_video
    staged = images.stage_video(video, tmp_path / "staged", every=5, keep_dir=tmp_path / "frames")
    assert [im.source for im in staged.images] == [0, 5, 10]
    assert staged.names == ["frame_000000.png", "frame_000005.png", "frame_000010.png"]
    assert sorted(p.name for p in (tmp_path / "frames").iterdir()) == staged.names
    with pytest.raises(images.InputError, match="no such video"):
        images.stage_video(tmp_path / "missing.mp4", tmp_path / "s2")


# ----------------------------------------------------------------------------- COLMAP in a child process


def test_colmap_failure_and_timeout_are_reported_not_fatal(colmap_seq, tmp_path):
    root, _ = colmap_seq
    params = {
        "database": str(tmp_path / "db.db"),
        "image_dir": str(root / "images"),
        "image_names": [],
        "camera_model": "SIMPLE_RADIAL",
        "threads": 1,
        "max_image_size": 640,
        "max_num_features": 500,
        "camera_params": "1,2",
    }  # wrong number of parameters: COLMAP's check fails in the child
    with pytest.raises(reconstruct.ReconstructionError, match="features failed.*Invalid camera parameters"):
        reconstruct.run_stage("features", params, tmp_path)
    params["camera_params"] = ""
    with pytest.raises(reconstruct.ReconstructionError, match="did not finish within"):
        reconstruct.run_stage("features", params, tmp_path, timeout=0.01)


def test_cli_reports_a_colmap_timeout_with_status_4_and_keeps_the_logs(colmap_seq, tmp_path, capsys):
    root, _ = colmap_seq
    rc, line = run_cli(
        [
            "build",
            "--images",
            root / "images",
            "--out",
            tmp_path / "out",
            "--timeout",
            "0.01",
            "--work",
            tmp_path / "work",
        ],
        capsys,
    )
    assert rc == 4 and "COLMAP features did not finish within 0.01 s" in line
    assert not (tmp_path / "out").exists() and (tmp_path / "work" / "features.log").is_file()


@pytest.mark.slow
def test_console_script_help():
    import subprocess
    import sys

    script = Path(sys.executable).parent / "sfm-labels"
    res = subprocess.run([str(script), "build", "--help"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and "--camera-model" in res.stdout and "--pairs" in res.stdout


# ----------------------------------------------------------------------------- refusals (exit 2 / 3, no OUT)


def test_refuses_empty_dir(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    rc, line = run_cli(["build", "--images", tmp_path / "empty", "--out", tmp_path / "out"], capsys)
    assert rc == 2 and "empty" in line and line.startswith("sfm-labels:")
    assert not (tmp_path / "out").exists()


def test_refuses_all_unreadable(tmp_path, capsys):
    src = tmp_path / "junk"
    src.mkdir()
    (src / "a.jpg").write_bytes(b"not a jpeg")
    (src / "b.txt").write_text("text")
    rc, line = run_cli(["build", "--images", src, "--out", tmp_path / "out"], capsys)
    assert rc == 2 and "none of its 2 file(s) is a readable image" in line
    assert not (tmp_path / "out").exists()


def test_refuses_two_identical_images(orbit_seq, tmp_path, capsys):
    root, _ = orbit_seq
    src = tmp_path / "twins"
    src.mkdir()
    for n in ("one.png", "two.png"):
        (src / n).write_bytes((root / "images" / "frame_000.png").read_bytes())
    rc, line = run_cli(["build", "--images", src, "--out", tmp_path / "out"], capsys)
    assert rc == 3 and "refused" in line and "1 distinct image" in line
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_refuses_static_camera(orbit_seq, tmp_path, capsys):
    root, _ = orbit_seq
    src = tmp_path / "static"
    src.mkdir()
    img = cv2.imread(str(root / "images" / "frame_004.png")).astype(np.float32)
    rng = np.random.default_rng(10)
    for k in range(5):  # one viewpoint, sensor noise only
        cv2.imwrite(str(src / f"s{k}.png"), np.clip(img + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8))
    report = tmp_path / "report.json"
    rc, line = run_cli(
        ["build", "--images", src, "--out", tmp_path / "out", "--threads", "2", "--report", report], capsys
    )
    assert rc == 3 and "the camera did not move" in line
    assert not (tmp_path / "out").exists()
    rep = json.loads(report.read_text())
    assert rep["status"] == "refused" and any(
        g["name"] == "static_pair_fraction" and not g["passed"] for g in rep["gates"]
    )


@pytest.mark.slow
def test_refuses_object_turning_in_front_of_a_static_camera(tmp_path, capsys):
    src = tmp_path / "turntable"
    synthetic.orbit_sequence(src, num_frames=6, size=256, arc_deg=60, turntable=True)
    old = tmp_path / "out"
    old.mkdir()
    (old / "marker").write_text("previous dataset")
    rc, line = run_cli(["build", "--images", src, "--out", old, "--threads", "2", "--force"], capsys)
    assert rc == 3 and "the camera did not move" in line
    # a refused run replaces nothing and leaves no half-written sibling behind
    assert sorted(p.name for p in old.iterdir()) == ["marker"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "turntable"]


def test_refuses_existing_out_and_bad_arguments(colmap_seq, tmp_path, capsys):
    root, _ = colmap_seq
    (tmp_path / "out").mkdir()
    rc, line = run_cli(["build", "--images", root / "images", "--out", tmp_path / "out"], capsys)
    assert rc == 2 and "already exists" in line
    rc, line = run_cli(["build", "--images", root / "images", "--out", tmp_path / "o2", "--pairs", "-3"], capsys)
    assert rc == 2 and "--pairs" in line
    with pytest.raises(SystemExit) as e:  # argparse: unknown choice
        cli.main(["build", "--images", str(root / "images"), "--out", str(tmp_path / "o3"), "--mapper", "magic"])
    assert e.value.code == 2


# ----------------------------------------------------------------------------- accuracy with exact ground truth


def _check_accuracy(out: Path, truth: synthetic.GroundTruth) -> dict:
    figures = evaluate.evaluate_dataset(out, truth.poses)
    assert figures["missing_pairs"] == 0
    assert figures["rotation_median_deg"] <= MAX_MEDIAN_ROT_DEG, figures
    assert figures["rotation_auc5"] >= MIN_AUC5, figures
    assert figures["translation_median_deg"] <= 1.0, figures
    assert figures["translation_auc5"] >= MIN_AUC5, figures
    return figures


@pytest.mark.slow
def test_accuracy_pycolmap_synthetic(colmap_built):
    out, truth = colmap_built
    _check_accuracy(out, truth)


@pytest.mark.slow
def test_accuracy_rendered_orbit_with_masks(orbit_built):
    out, truth = orbit_built
    _check_accuracy(out, truth)


@pytest.mark.slow
def test_video_input_with_the_global_mapper(orbit_video, orbit_seq, tmp_path, capsys):
    _, truth = orbit_seq
    out = tmp_path / "ds"
    rc, line = run_cli(
        [
            "build",
            "--video",
            orbit_video,
            "--every",
            "1",
            "--out",
            out,
            "--mapper",
            "global",
            "--threads",
            "1",  # GLOMAP is deterministic for a seed on one thread; on two, 1 CI run in many mis-placed a view
            "--size",
            "64",
            "--pairs",
            "3",
        ],
        capsys,
    )
    assert rc == 0, line
    ds = load_dataset(out)
    assert all(v.extra["source_video"] == "clip.avi" for v in ds.views.values())
    assert all(
        abs(int(ds.views[a].extra["source_image"]) - int(ds.views[b].extra["source_image"])) <= 3 for a, b in ds.pairs
    )
    # video frame k is the orbit's frame_{k:03d}.png
    est = {f"frame_{v.extra['source_image']:03d}.png": v.cam_from_world for v in ds.views.values()}
    figures = evaluate.summarize(*evaluate.relative_pose_errors(est, truth.poses))
    assert figures["rotation_median_deg"] <= MAX_MEDIAN_ROT_DEG and figures["rotation_auc5"] >= MIN_AUC5, figures


# ----------------------------------------------------------------------------- the output as training data


def _align(est: dict[str, np.ndarray], truth: dict[str, np.ndarray]) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) with est_world = s R truth_world + t, from the camera centres (Umeyama)."""
    names = sorted(est)
    c_est = np.stack([-est[n][:3, :3].T @ est[n][:3, 3] for n in names])
    c_gt = np.stack([-truth[n][:3, :3].T @ truth[n][:3, 3] for n in names])
    me, mg = c_est.mean(0), c_gt.mean(0)
    U, S, Vt = np.linalg.svd((c_est - me).T @ (c_gt - mg))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / np.sum((c_gt - mg) ** 2)
    return s, R, me - s * R @ mg


def test_output_loads_and_pairs_carry_the_true_relative_poses(orbit_built):
    out, truth = orbit_built
    ds = load_dataset(out)
    assert ds.meta["source"] == "sfm" and ds.meta["canonical_frame"] is False and ds.meta["category"] == "car"
    assert ds.image_size == (96, 96)
    centres = np.stack([np.linalg.inv(v.cam_from_world)[:3, 3] for v in ds.views.values()])
    assert np.median(np.linalg.norm(centres, axis=1)) == pytest.approx(DEFAULT_CAMERA_DISTANCE, rel=1e-6)
    pairs = PairDataset(ds)
    assert len(pairs) == len(ds.pairs) > 0
    by_id = {v.id: str(v.extra["source_image"]) for v in ds.views.values()}
    for i in range(0, len(pairs), 7):
        item = pairs[i]
        a, b = ds.pairs[i]
        T_gt = relative_pose(torch.from_numpy(truth.poses[by_id[a]]), torch.from_numpy(truth.poses[by_id[b]])).numpy()
        T = item["T_b_a"].double().numpy()
        dR = T[:3, :3].T @ T_gt[:3, :3]
        assert math.degrees(Rotation.from_matrix(dR).magnitude()) < 1.0
        cos = T[:3, 3] @ T_gt[:3, 3] / (np.linalg.norm(T[:3, 3]) * np.linalg.norm(T_gt[:3, 3]))
        assert cos > math.cos(math.radians(2.0))
        assert item["image_a"].shape == (3, 96, 96) and item["mask_a"].shape == (96, 96)


def test_stored_K_and_pose_project_the_object_onto_its_stored_mask(orbit_built):
    """Geometry (true mesh, aligned by camera centres) against pixels (the resampled mask)."""
    out, truth = orbit_built
    ds = load_dataset(out)
    est = {str(v.extra["source_image"]): v.cam_from_world for v in ds.views.values()}
    s, R, t = _align(est, truth.poses)
    X = s * truth.points @ R.T + t
    for v in list(ds.views.values())[::3]:
        mask = cv2.imread(str(v.mask), cv2.IMREAD_GRAYSCALE) > 0
        Xc = X @ v.cam_from_world[:3, :3].T + v.cam_from_world[:3, 3]
        uv = (Xc[:, :2] / Xc[:, 2:]) @ v.K[:2, :2].T + v.K[:2, 2]
        ys, xs = np.nonzero(mask)
        # the silhouette's extent and the projected mesh's extent agree to about a pixel
        np.testing.assert_allclose(uv.min(0), [xs.min(), ys.min()], atol=1.5)
        np.testing.assert_allclose(uv.max(0), [xs.max(), ys.max()], atol=1.5)


def test_report_and_trajectory_picture(colmap_built):
    out, _ = colmap_built
    rep = json.loads((out / "report.json").read_text())
    assert rep["status"] == "ok" and all(g["passed"] for g in rep["gates"])
    rec = rep["reconstruction"]
    assert rec["registered"] == rep["input"]["images_used"] == 8
    assert 0 < rec["mean_reprojection_error_px"] < 1.5
    assert rec["camera"]["focal_px"] == pytest.approx(1.25 * 640, rel=0.02)  # synthetic truth: 800 px
    assert rep["pairs"]["accepted"] + rep["pairs"]["rejected"] == 28
    assert set(rep["timings_s"]) >= {"read", "features", "matching", "mapping", "views", "total"}
    views_ = [json.loads(line) for line in (out / "views.jsonl").read_text().splitlines()]
    assert sorted(v["source_image"] for v in views_) == sorted(f"camera000001_frame{k:06d}.png" for k in range(8))
    picture = cv2.imread(str(out / "trajectory.png"))
    assert picture is not None and picture.shape[0] > 200 and picture.std() > 10
