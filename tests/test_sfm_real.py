"""sfm_labels on objects moved before a fixed camera: feature masks, the mixed-motion gate,
GrabCut masks, the depth/ICP reference, and the real ViSP castel sequence end to end.

The castel test fetches Debian's visp-images-data (apt-get download + dpkg -x, about
75 MB, cached in $KPN_DATA_CACHE or ~/.cache/kpn); where that cannot run it is skipped
with the reason. Its images are not in the repository (GPL-2, Inria).
"""
from __future__ import annotations

import json
import os
from itertools import combinations

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sfm_labels import castel, cli, evaluate, gates, reconstruct, rgbd, synthetic
from sfm_labels.reconstruct import PairMotion

# The bar on the real sequence: relative rotations within 1 degree (median) of the reference.
MAX_REAL_MEDIAN_DEG = 1.0
MAX_SYNTHETIC_TURNTABLE_DEG = 2.5


def run_cli(args, capsys) -> tuple[int, str]:
    rc = cli.main([str(a) for a in args])
    err = capsys.readouterr().err.strip().splitlines()
    return rc, (err[-1] if err else "")


# ----------------------------------------------------------------------------- feature masks


def test_feature_masks_use_colmaps_names_and_erode(tmp_path):
    m = np.zeros((100, 120), bool)
    cv2.circle(m.view(np.uint8), (60, 50), 30, 1, -1)
    out = reconstruct.write_feature_masks({"a.png": m}, tmp_path / "fm", erode_px=5)
    written = cv2.imread(str(out / "a.png.png"), cv2.IMREAD_GRAYSCALE) > 0  # COLMAP's <image name>.png
    # eroding a disc of radius 30 by 5 px leaves a disc of radius 25 (area within a ring's pixels)
    assert abs(written.sum() - np.pi * 25**2) < 2 * np.pi * 25
    assert not (written & ~m).any()


def test_colmap_extracts_features_only_inside_the_mask(tmp_path):
    rng = np.random.default_rng(0)
    img = synthetic.feature_texture(rng, size=320, blobs=1500)[:240]
    image_dir = tmp_path / "images"
    image_dir.mkdir()
    for k in range(2):
        cv2.imwrite(str(image_dir / f"i{k}.png"), img)
    m = np.zeros((240, 320), bool)
    m[:, :160] = True  # left half only
    fm = reconstruct.write_feature_masks({"i0.png": m, "i1.png": m}, tmp_path / "fm")
    db = reconstruct.extract_features(tmp_path / "db.db", image_dir, ["i0.png", "i1.png"], (240, 320),
                                      max_image_size=320, threads=1, timeout=120, mask_dir=fm)
    import pycolmap

    d = pycolmap.Database.open(str(db))
    try:
        kps = [np.asarray(d.read_keypoints(im.image_id))[:, :2] for im in d.read_all_images()]
    finally:
        d.close()
    assert all(len(k) > 50 for k in kps)
    assert all(k[:, 0].max() <= 160.5 for k in kps)  # COLMAP pixel coordinates: centre of the first pixel at 0.5


# ----------------------------------------------------------------------------- the mixed-motion gate


def _motions(static: float, moving: float, n: int = 20) -> list[PairMotion]:
    return [PairMotion(f"a{k}", f"b{k}", 200, static, 0.0, moving, 12.0) for k in range(n)]


def test_mixed_motion_gate_passes_a_moving_camera_and_refuses_a_still_background():
    cfg = gates.GateConfig()
    assert gates.mixed_motion_gate(_motions(0.01, 0.95), cfg).passed
    # pairs that barely moved (everything static) are not evidence of two motions
    assert gates.mixed_motion_gate(_motions(0.9, 0.05), cfg).passed
    g = gates.mixed_motion_gate(_motions(0.45, 0.5), cfg)
    assert not g.passed and g.value == 1.0 and "pass --masks" in g.reason and "two motions" in g.reason
    assert "too much static background" in gates.mixed_motion_gate(_motions(0.45, 0.5), cfg, masked=True).reason
    # the threshold is the fraction of mixed pairs among the moving ones
    mixed = _motions(0.45, 0.5, 4) + _motions(0.01, 0.95, 6)
    assert gates.mixed_motion(mixed, cfg)["mixed_pair_fraction"] == pytest.approx(0.4)
    assert gates.mixed_motion_gate(mixed, cfg).passed


def test_a_moving_camera_has_no_mixed_pairs(tmp_path):
    synthetic.colmap_sequence(tmp_path / "images", num_frames=6, width=480, height=360)
    names = sorted(p.name for p in (tmp_path / "images").iterdir())
    db = reconstruct.extract_features(tmp_path / "db.db", tmp_path / "images", names, (360, 480), max_image_size=480,
                                      threads=2, timeout=300)
    reconstruct.match_features(db, "exhaustive", 2, 300)
    mm = gates.mixed_motion(reconstruct.pair_motions(db), gates.GateConfig())
    assert mm["moving_pairs"] >= 10 and mm["mixed_pair_fraction"] == 0.0, mm


# ----------------------------------------------------------------------------- ICP reference


def test_icp_recovers_a_known_rigid_motion():
    rng = np.random.default_rng(3)
    u, v = rng.uniform(-0.1, 0.1, (2, 4000))
    pts = np.stack([u, v, 0.4 + 0.03 * np.sin(25 * u) * np.cos(18 * v) + 0.02 * u], 1)  # a bumpy patch, metres
    R_true = Rotation.from_rotvec(np.radians(6.0) * np.array([0.3, -0.8, 0.5]) / np.linalg.norm([0.3, -0.8, 0.5]))
    t_true = np.array([0.004, -0.006, 0.003])
    dst = R_true.apply(pts) + t_true + rng.normal(0, 2e-4, pts.shape)
    T, info = rgbd.icp(pts[::2], dst, max_dist_m=0.02, iterations=60)
    err = Rotation.from_matrix(T[:3, :3]) * R_true.inv()
    assert np.degrees(err.magnitude()) < 0.05
    assert np.linalg.norm(T[:3, 3] - t_true) < 5e-4
    assert info["rmse_m"] < 5e-4


def test_backproject_inverts_the_projection():
    K = np.array([[500.0, 0, 31.5], [0, 510.0, 23.5], [0, 0, 1]])
    z = np.full((48, 64), 0.5)
    z[0, 0] = 0.0
    P = rgbd.backproject(z, K)
    assert len(P) == 48 * 64 - 1
    uv = P @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    grid = np.stack(np.meshgrid(np.arange(64), np.arange(48)), -1).reshape(-1, 2)[1:]
    assert np.allclose(uv, grid)


# ----------------------------------------------------------------------------- an object turned before a fixed camera


@pytest.fixture(scope="module")
def turntable(tmp_path_factory):
    root = tmp_path_factory.mktemp("turntable")
    truth = synthetic.orbit_sequence(root / "images", num_frames=8, size=384, arc_deg=60, turntable=True,
                                     distance=1.8, masks_dir=root / "masks")
    return root, truth


def test_turntable_with_masks_is_the_objects_motion_and_without_is_refused(turntable, tmp_path, capsys):
    root, truth = turntable
    focal = f"{truth.K[0, 0]:.4f}"
    rep = tmp_path / "masked.json"
    rc, line = run_cli(["build", "--images", root / "images", "--masks", root / "masks", "--out", tmp_path / "m",
                        "--focal", focal, "--threads", "1", "--size", "64", "--report", rep], capsys)
    assert rc == 0, line
    r = json.loads(rep.read_text())
    assert r["input"]["feature_masks"] and r["matching"]["motion_groups"]["mixed_pair_fraction"] <= 0.5
    s = evaluate.evaluate_dataset(tmp_path / "m", truth.poses)  # camera-from-object poses
    # Measured 0.37-0.54 deg on the earlier procedural car, 1.9-2.0 on the one with front/back cues
    # (its gridded grille is repetitive texture to SIFT); the real castel sequence meets the 1-degree
    # bar of a real object before a fixed camera (test_castel_... below).
    assert s["missing_pairs"] == 0 and s["rotation_median_deg"] < MAX_SYNTHETIC_TURNTABLE_DEG
    rc, line = run_cli(["build", "--images", root / "images", "--out", tmp_path / "n", "--focal", focal,
                        "--threads", "2", "--size", "64"], capsys)
    assert rc == 3 and "refused" in line and not (tmp_path / "n").exists()


def test_masks_command_follows_the_object_and_writes_a_preview(turntable, tmp_path, capsys):
    root, _ = turntable
    truth = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) > 0 for p in sorted((root / "masks").glob("*.png"))]
    ys, xs = np.nonzero(truth[0])
    box = f"{xs.min() - 12},{ys.min() - 12},{xs.max() + 13},{ys.max() + 13}"
    out = tmp_path / "masks"
    rc, line = run_cli(["masks", "--images", root / "images", "--box", box, "--out", out], capsys)
    assert rc == 0 and "preview.png" in line
    made = [cv2.imread(str(out / f"frame_{k:03d}.png"), cv2.IMREAD_GRAYSCALE) > 0 for k in range(len(truth))]
    iou = [(a & b).sum() / (a | b).sum() for a, b in zip(made, truth, strict=True)]
    assert np.median(iou) > 0.85 and min(iou) > 0.8, iou
    sheet = cv2.imread(str(out / "preview.png"))
    assert sheet is not None and sheet.shape[1] == 6 * 200
    # bad input: a box outside the image, an existing output
    bad = ["masks", "--images", root / "images", "--box", "700,700,800,800", "--out", tmp_path / "x"]
    rc, line = run_cli(bad, capsys)
    assert rc == 2 and "not inside" in line and not (tmp_path / "x").exists()
    rc, line = run_cli(["masks", "--images", root / "images", "--box", box, "--out", out], capsys)
    assert rc == 2 and "already exists" in line


# ----------------------------------------------------------------------------- the real castel sequence


@pytest.fixture(scope="module")
def castel_seq():
    try:
        folder = castel.fetch()
    except castel.FetchError as e:
        pytest.skip(f"ViSP castel sequence not available: {e}")
    return castel.load(folder, list(range(0, castel.NUM_FRAMES, 2)))  # 15 frames keep the test short


@pytest.mark.slow
def test_castel_with_masks_matches_the_depth_reference_and_without_is_refused(castel_seq, tmp_path, capsys):
    seq = castel_seq
    obj_masks = castel.object_masks(seq)
    pairs = list(combinations(range(len(seq.names)), 2))
    # Every 4th depth pixel (the default is every 3rd): 2.3x faster, within 0.03 deg median (0.13 max) of it
    ref, info = castel.reference_motion(seq, pairs, step=4)
    assert max(i["rmse_m"] for i in info.values()) < 1.5e-3  # the reference fits the depth to the sensor's noise
    true_deg = [np.degrees(Rotation.from_matrix(T[:3, :3]).magnitude()) for T in ref.values()]
    assert np.median(true_deg) > 3.0  # the object really turned
    img_dir, mask_dir = castel.write_inputs(seq, tmp_path / "in", obj_masks)
    focal = f"{castel.K_COLOR[0, 0]:.4f}"
    rc, line = run_cli(["build", "--images", img_dir, "--masks", mask_dir, "--out", tmp_path / "m", "--focal", focal,
                        "--threads", "2", "--size", "64"], capsys)
    assert rc == 0, line
    err = castel.rotation_errors_deg(castel.dataset_poses(tmp_path / "m"), ref, seq.names)
    assert np.median(err) < MAX_REAL_MEDIAN_DEG, np.median(err)
    rep = tmp_path / "n.json"
    rc, line = run_cli(["build", "--images", img_dir, "--out", tmp_path / "n", "--focal", focal, "--threads", "2",
                        "--size", "64", "--report", rep], capsys)
    assert rc == 3 and "two motions" in line and "--masks" in line, line
    assert not (tmp_path / "n").exists()
    assert json.loads(rep.read_text())["status"] == "refused"
