"""Detector: input-pixel mapping under crop/resize, intrinsics, relative pose, CLI."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
from helpers import SMALL_SIZE, small_model

from kpn_core.checkpoint import SHIPPED_MODEL, save_model
from kpn_core.cli import main
from kpn_core.config import DEFAULT_FOV_DEG
from kpn_core.crops import (
    centre_square_crop,
    crop_and_resize,
    input_to_model_K,
    input_to_model_uv,
    model_to_input_K,
    model_to_input_uv,
    square_box_around,
)
from kpn_core.geometry import intrinsics_from_fov, procrustes, project
from kpn_core.pose import pose_covariance, pose_from_keypoints
from kpn_core.predict import Detector

SIZE = SMALL_SIZE


@pytest.fixture(scope="module")
def detector() -> Detector:
    return Detector(small_model())


def random_image(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)


def blob_image(h: int, w: int, u0: float, v0: float, sigma: float) -> np.ndarray:
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    g = np.exp(-((u - u0) ** 2 + (v - v0) ** 2) / (2 * sigma**2))
    return np.repeat((255 * g).round().astype(np.uint8)[..., None], 3, axis=2)


def centroid(img: np.ndarray) -> np.ndarray:
    g = img[..., 0].astype(np.float64)
    v, u = np.mgrid[0 : g.shape[0], 0 : g.shape[1]]
    return np.array([(g * u).sum(), (g * v).sum()]) / g.sum()


# ----------------------------------------------------------------------------- the crop map


def test_uv_map_round_trips_and_matches_closed_form():
    rng = np.random.default_rng(1)
    crop = (17, -5, 90, 60)
    uv = rng.uniform(-0.5, SIZE - 0.5, (20, 2))
    back = model_to_input_uv(uv, crop, SIZE)
    np.testing.assert_allclose(input_to_model_uv(back, crop, SIZE), uv, atol=1e-12)
    # Pixel edges map to crop edges: model u = -0.5 is input u = x0 - 0.5; u = S - 0.5 is x0 + w - 0.5.
    edges = model_to_input_uv(np.array([[-0.5, -0.5], [SIZE - 0.5, SIZE - 0.5]]), crop, SIZE)
    np.testing.assert_allclose(edges, [[16.5, -5.5], [106.5, 54.5]], atol=1e-12)


def test_K_map_agrees_with_uv_map():
    """Projecting with the network-input K equals projecting with the input K, then mapping."""
    rng = np.random.default_rng(2)
    K_in = np.array([[300.0, 0.5, 61.0], [0.0, 280.0, 44.0], [0.0, 0.0, 1.0]])
    crop = (20, 3, 70, 70)
    X = torch.from_numpy(rng.uniform([-1, -1, 5], [1, 1, 9], (15, 3)))
    uv_in = project(X, torch.from_numpy(K_in)).numpy()
    K_net = input_to_model_K(K_in, crop, SIZE)
    np.testing.assert_allclose(
        project(X, torch.from_numpy(K_net)).numpy(), input_to_model_uv(uv_in, crop, SIZE), atol=1e-9
    )
    np.testing.assert_allclose(model_to_input_K(K_net, crop, SIZE), K_in, atol=1e-12)


@pytest.mark.parametrize(
    "shape, crop",
    [
        ((128, 160), (40, 20, 64, 64)),
        ((64, 96), (16, 0, 64, 64)),
        ((48, 40), (-3, 2, 16, 16)),
        ((100, 100), (10, 30, 64, 32)),
    ],
)
def test_crop_and_resize_follows_the_uv_map(shape, crop):
    """A blob's centroid in the resized crop maps back to its input position (area and bilinear resize)."""
    x0, y0, w, h = crop
    u0, v0 = x0 + 0.43 * w, y0 + 0.57 * h
    img = blob_image(*shape, u0, v0, sigma=min(w, h) / 12)
    net = crop_and_resize(img, crop, SIZE)
    assert net.shape == (SIZE, SIZE, 3)
    back = model_to_input_uv(centroid(net), crop, SIZE)
    np.testing.assert_allclose(back, [u0, v0], atol=0.02 * max(w, h) / SIZE + 0.05)


def test_crop_outside_the_image_is_black():
    img = np.full((20, 20, 3), 200, np.uint8)
    out = crop_and_resize(img, (-10, -10, 20, 20), 20)
    assert (out[:10, :] == 0).all() and (out[:, :10] == 0).all() and (out[10:, 10:] == 200).all()


def test_square_box_around():
    assert square_box_around((10, 20, 40, 20)) == (10, 10, 40, 40)
    x0, y0, w, h = square_box_around((10, 20, 41, 20), margin=0.5)
    assert w == h == 62 and abs((x0 + w / 2) - 30.5) <= 0.5 and abs((y0 + h / 2) - 30) <= 0.5
    with pytest.raises(ValueError, match="positive size"):
        square_box_around((0, 0, 0, 10))


def test_cli_predict_defaults_equal_the_library_defaults():
    import argparse
    import inspect

    from kpn_core.cli import predict as cli_predict

    args = cli_predict.add_parser(argparse.ArgumentParser().add_subparsers()).parse_args(["--ckpt", "m", "x.png"])
    lib = inspect.signature(Detector.from_checkpoint).parameters
    assert (args.device, args.precision, args.batch) == tuple(
        lib[k].default for k in ("device", "precision", "batch_size")
    )


def test_centre_square_crop():
    assert centre_square_crop(480, 640) == (80, 0, 480, 480)
    assert centre_square_crop(641, 480) == (0, 80, 480, 480)


# ----------------------------------------------------------------------------- the detector


def test_prediction_shapes_and_points_consistent_with_K(detector):
    img = random_image(60, 90)
    K = np.array([[120.0, 0.0, 44.0], [0.0, 118.0, 31.0], [0.0, 0.0, 1.0]])
    for k_arg, source in ((None, "model_default"), (K, "given")):
        p = detector(img, K=k_arg)
        n = detector.num_keypoints
        assert p.uv.shape == (n, 2) and p.z.shape == (n,) and p.points_cam.shape == (n, 3)
        assert p.flag in (0, 1) and p.intrinsics_source == source and p.crop == (15, 0, 60, 60)
        np.testing.assert_allclose(
            project(torch.from_numpy(p.points_cam), torch.from_numpy(p.K)).numpy(), p.uv, atol=1e-9
        )
        np.testing.assert_allclose(p.points_cam[:, 2], p.z)
        np.testing.assert_allclose(p.uv, model_to_input_uv(p.uv_model, p.crop, SIZE))
        json.dumps(p.to_dict())
    np.testing.assert_array_equal(p.K, K)


def test_default_intrinsics_and_depth_scale(detector):
    np.testing.assert_allclose(detector.K_model, intrinsics_from_fov(DEFAULT_FOV_DEG, SIZE, SIZE).numpy())
    img = random_image(64, 64, seed=3)
    p0 = detector(img)
    assert p0.depth_scale == pytest.approx(1.0)
    np.testing.assert_allclose(input_to_model_K(p0.K, p0.crop, SIZE), detector.K_model, atol=1e-9)
    # The same camera given explicitly changes nothing; twice the focal length doubles the
    # object's distance and keeps its relief (kpn_core.geometry.depth_at_focal).
    p1 = detector(img, K=p0.K)
    np.testing.assert_allclose(p1.points_cam, p0.points_cam, atol=1e-9)
    K2 = p0.K.copy()
    K2[0, 0] *= 2
    K2[1, 1] *= 2
    p2 = detector(img, K=K2)
    assert p2.depth_scale == pytest.approx(2.0)
    assert p2.z.mean() == pytest.approx(2 * p0.z.mean(), rel=1e-9)
    np.testing.assert_allclose(p2.z - p2.z.mean(), p0.z - p0.z.mean(), atol=1e-9)
    np.testing.assert_allclose(p2.uv, p0.uv)


def test_checkpoint_info_overrides_default_intrinsics(tmp_path):
    K = [[50.0, 0.0, 15.5], [0.0, 50.0, 15.5], [0.0, 0.0, 1.0]]
    path = save_model(tmp_path / "model", small_model(), info={"intrinsics": K})
    np.testing.assert_array_equal(Detector.from_checkpoint(tmp_path).K_model, K)
    path = save_model(tmp_path / "fov", small_model(), info={"fov_deg": 40.0})
    np.testing.assert_allclose(Detector.from_checkpoint(path).K_model, intrinsics_from_fov(40.0, SIZE, SIZE).numpy())


def test_translated_and_scaled_inputs_map_consistently(detector):
    """The same network input reached by pasting at an offset, or by 2x enlarging, gives mapped keypoints."""
    base = random_image(SIZE, SIZE, seed=4)
    ref = detector(base)
    canvas = random_image(100, 140, seed=5)
    x0, y0 = 57, 23
    canvas[y0 : y0 + SIZE, x0 : x0 + SIZE] = base
    shifted = detector(canvas, crop=(x0, y0, SIZE, SIZE))
    np.testing.assert_allclose(shifted.uv, ref.uv + [x0, y0], atol=1e-5)
    big = cv2.resize(base, (2 * SIZE, 2 * SIZE), interpolation=cv2.INTER_NEAREST)  # area-resizes back exactly
    scaled = detector(big)
    np.testing.assert_allclose(scaled.uv, 2 * (ref.uv + 0.5) - 0.5, atol=1e-4)
    # Same pixels, same default camera at the network input: depth is unchanged.
    np.testing.assert_allclose(scaled.z, ref.z, rtol=1e-6)


def test_batched_equals_single(detector):
    imgs = [random_image(40, 50, seed=s) for s in range(3)] + [random_image(70, 33, seed=9)]
    batch = detector(imgs, crop=[None, (0, 0, 40, 40), None, None])
    singles = [detector(imgs[0]), detector(imgs[1], crop=(0, 0, 40, 40)), detector(imgs[2]), detector(imgs[3])]
    for b, s in zip(batch, singles, strict=True):
        np.testing.assert_allclose(b.uv, s.uv, atol=1e-4)
        np.testing.assert_allclose(b.z, s.z, rtol=1e-5)


def test_predict_batch_checks_lengths(detector):
    """Ks or crops shorter than the images used to drop images silently (zip)."""
    imgs = [random_image(40, 50, seed=s) for s in range(3)]
    assert len(detector.predict_batch(imgs, [None] * 3, [None] * 3)) == 3
    with pytest.raises(ValueError, match="Ks: got 1 values for 3 images"):
        detector.predict_batch(imgs, [None], [None] * 3)
    with pytest.raises(ValueError, match="crops: got 2 values for 3 images"):
        detector.predict_batch(imgs, [None] * 3, [None] * 2)


def test_bad_inputs_name_the_culprit(detector, tmp_path):
    with pytest.raises(ValueError, match="image 0: expected an \\(H, W, 3\\) uint8"):
        detector(np.zeros((10, 10), np.uint8))
    with pytest.raises(ValueError, match="image 0: K must be"):
        detector(random_image(10, 10), K=np.eye(3) * 0)
    with pytest.raises(ValueError, match="crop must have a positive"):
        detector(random_image(10, 10), crop=(0, 0, 0, 5))
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"not a png")
    with pytest.raises(ValueError, match="broken.png: not a readable image"):
        detector.predict_paths([bad])


# ----------------------------------------------------------------------------- relative pose


def random_rigid(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, rng.normal(size=3)
    return T


class _P:  # the only field pose_from_keypoints reads
    def __init__(self, points_cam):
        self.points_cam = points_cam


def test_pose_from_keypoints_recovers_a_rigid_motion():
    rng = np.random.default_rng(6)
    a = rng.normal(size=(10, 3)) + [0, 0, 7]
    T = random_rigid(rng)
    b = a @ T[:3, :3].T + T[:3, 3]
    T_hat, rms = pose_from_keypoints(_P(a), _P(b))
    np.testing.assert_allclose(T_hat, T, atol=1e-9)
    assert rms < 1e-9
    noise = rng.normal(scale=0.01, size=b.shape)
    _, rms = pose_from_keypoints(_P(a), _P(b + noise))
    assert 0.3 * 0.01 * np.sqrt(3) < rms < 0.01 * np.sqrt(3)


def test_pose_covariance_matches_monte_carlo():
    """The first-order covariance agrees with the spread of Procrustes estimates under noise."""
    rng = np.random.default_rng(7)
    n, sigma, trials = 10, 0.02, 4000
    a = rng.normal(size=(n, 3)) * [1.0, 0.6, 0.3] + [0.2, -0.1, 7.0]
    T = random_rigid(rng)
    b = a @ T[:3, :3].T + T[:3, 3]
    noisy = torch.from_numpy(b + rng.normal(scale=sigma, size=(trials, n, 3)))
    T_hat = procrustes(torch.from_numpy(a).expand(trials, n, 3), noisy).numpy()
    dR = T_hat[:, :3, :3] @ T[:3, :3].T  # exp([dtheta]) in frame b
    dtheta = np.stack([dR[:, 2, 1] - dR[:, 1, 2], dR[:, 0, 2] - dR[:, 2, 0], dR[:, 1, 0] - dR[:, 0, 1]], 1) / 2
    samples = np.hstack([T_hat[:, :3, 3] - T[:3, 3], dtheta])
    mc = np.cov(samples.T)
    # The rms a residual has on average for this sigma: E[sum r^2] = (3N - 6) sigma^2.
    rms = sigma * np.sqrt((3 * n - 6) / (3 * n))
    cov = pose_covariance(a, T, rms)
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), np.sqrt(np.diag(mc)), rtol=0.06)
    corr = lambda c: c / np.sqrt(np.outer(np.diag(c), np.diag(c)))  # noqa: E731
    np.testing.assert_allclose(corr(cov), corr(mc), atol=0.06)


def test_pose_covariance_is_the_inverse_of_the_finite_difference_information():
    """sigma^2 (J^T J)^-1 with J the residual Jacobian by central differences (SciPy rotations)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    n = 12
    a = rng.normal(size=(n, 3)) * [1.0, 0.5, 0.3]
    T = random_rigid(rng)

    def residuals(x):  # x = (dt, dtheta): R = exp([dtheta]_x) R_hat, t = t_hat + dt
        R = Rotation.from_rotvec(x[3:]).as_matrix() @ T[:3, :3]
        return (a @ R.T + T[:3, 3] + x[:3]).ravel()

    eps = 1e-6
    J = np.stack([(residuals(e * eps) - residuals(-e * eps)) / (2 * eps) for e in np.eye(6)], axis=1)  # (3N, 6)
    rms = 0.03
    sigma2 = 3 * n * rms**2 / (3 * n - 6)
    np.testing.assert_allclose(pose_covariance(a, T, rms), sigma2 * np.linalg.inv(J.T @ J), rtol=1e-6, atol=1e-12)


# ----------------------------------------------------------------------------- CLI


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    return save_model(tmp_path_factory.mktemp("run") / "model", small_model())


def test_cli_predict_writes_json_and_overlays(model_file, tmp_path, capsys):
    paths = []
    for i, (h, w) in enumerate(((40, 60), (64, 64))):
        p = tmp_path / f"img{i}.png"
        cv2.imwrite(str(p), random_image(h, w, seed=i))
        paths.append(str(p))
    out = tmp_path / "pred.json"
    rc = main(
        [
            "predict",
            "--ckpt",
            str(model_file.with_suffix("")),
            *paths,
            "--json",
            str(out),
            "--overlay",
            str(tmp_path / "ov"),
            "--fx",
            "80",
        ]
    )
    assert rc == 0
    doc = json.loads(out.read_text())
    assert [d["image"] for d in doc["predictions"]] == paths
    first = doc["predictions"][0]
    assert len(first["uv"]) == 6 and first["intrinsics_source"] == "given"
    assert first["K"] == [[80.0, 0.0, 29.5], [0.0, 80.0, 19.5], [0.0, 0.0, 1.0]]
    # The file output equals the library's answer.
    ref = Detector.from_checkpoint(model_file)(
        cv2.cvtColor(cv2.imread(paths[0]), cv2.COLOR_BGR2RGB), K=np.array(first["K"])
    )
    np.testing.assert_allclose(first["uv"], ref.uv, atol=1e-4)
    for i in range(2):
        assert cv2.imread(str(tmp_path / "ov" / f"img{i}_keypoints.png")).shape[:2] == ((40, 60), (64, 64))[i]
    assert "img1.png: confidence" in capsys.readouterr().out
    assert all(0.0 <= d["confidence"] <= 1.0 for d in doc["predictions"])


def test_cli_predict_unreadable_image_exit_2(model_file, tmp_path, capsys):
    good = tmp_path / "ok.png"
    cv2.imwrite(str(good), random_image(20, 20))
    rc = main(["predict", "--ckpt", str(model_file), str(good), str(tmp_path / "missing.jpg")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "missing.jpg" in err and len(err.splitlines()) == 1


def test_cli_predict_K_file(model_file, tmp_path, capsys):
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), random_image(30, 30))
    kfile = tmp_path / "K.txt"
    kfile.write_text("90 0 14.5\n0 91 14.5\n0 0 1\n")
    assert main(["predict", "--ckpt", str(model_file), str(img), "--K", str(kfile), "--json", "-"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["predictions"][0]["K"][1][1] == 91.0
    bad = tmp_path / "K.json"
    bad.write_text("[[1, 2], [3, 4]]")
    assert main(["predict", "--ckpt", str(model_file), str(img), "--K", str(bad)]) == 2


def test_without_a_model_cli_and_detector_use_the_shipped_one(tmp_path, capsys):
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), random_image(48, 64))
    assert main(["predict", str(img), "--json", "-"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["model"] == str(SHIPPED_MODEL)
    ref = Detector.from_checkpoint()(cv2.cvtColor(cv2.imread(str(img)), cv2.COLOR_BGR2RGB))  # the library's default
    np.testing.assert_allclose(doc["predictions"][0]["uv"], ref.uv, atol=1e-4)


def test_eval_and_finetune_default_to_the_shipped_model_too():
    from kpn_core.cli import build_parser

    parser = build_parser()
    assert parser.parse_args(["eval", "--data", "d", "--out", "o"]).ckpt == str(SHIPPED_MODEL)
    assert parser.parse_args(["finetune", "--real", "d", "--out", "o"]).ckpt == str(SHIPPED_MODEL)


@pytest.mark.parametrize("precision, tol_px", [("fp32-fast", 1e-3), ("onnx", 1e-3), ("bf16", 0.5), ("auto", 0.5)])
def test_every_inference_path_through_the_detector_agrees_with_the_reference(precision, tol_px):
    """fp32-fast and ONNX Runtime compute the same float32 graph; bf16 stays within its 0.5 px guard."""
    model = small_model()
    imgs = [random_image(48, 64, seed=s) for s in range(3)]
    ref = Detector(model, precision="fp32")(imgs)
    det = Detector(model, precision=precision)
    assert det.precision == precision
    for r, f in zip(ref, det(imgs), strict=True):
        np.testing.assert_allclose(f.uv, r.uv, atol=tol_px * 48 / SIZE)  # network pixels -> input pixels
        np.testing.assert_allclose(f.z, r.z, rtol=1e-4 if tol_px < 0.1 else 0.02)
        assert f.flag == r.flag


def test_scaled_prediction_keeps_pixels_and_projection(tmp_path):
    """Prediction.scaled (model units -> metres) multiplies 3D only; projection still gives uv."""
    from kpn_core.predict import Prediction

    pred = Prediction(
        uv=np.array([[10.0, 20.0], [30.5, 4.0]]),
        z=np.array([7.0, 6.5]),
        points_cam=np.zeros((2, 3)),
        flag=1,
        K=np.array([[90.0, 0, 31.5], [0, 90.0, 31.5], [0, 0, 1]]),
        intrinsics_source="given",
        crop=(0, 0, 64, 64),
        depth_scale=1.0,
        image_size=(64, 64),
        uv_model=np.zeros((2, 2)),
    )
    Kinv = np.linalg.inv(pred.K)
    pred.points_cam = (Kinv @ np.c_[pred.uv, np.ones(2)].T).T * pred.z[:, None]
    m = pred.scaled(0.15)  # a 30 cm toy car
    np.testing.assert_allclose(m.z, pred.z * 0.15)
    np.testing.assert_allclose(m.points_cam, pred.points_cam * 0.15)
    uv = project(torch.from_numpy(m.points_cam), torch.from_numpy(m.K)).numpy()
    np.testing.assert_allclose(uv, pred.uv, atol=1e-9)
    with pytest.raises(ValueError, match="positive"):
        pred.scaled(0.0)
