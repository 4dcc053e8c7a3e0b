"""Evaluation: the metric path against oracles (ground-truth landmarks, SciPy, naive loops), and kpn eval."""

from __future__ import annotations

import csv
import json
import math

import cv2
import numpy as np
import pytest
import torch
from helpers import SMALL_SIZE, small_model
from scipy.spatial.transform import Rotation

from kpn_core.checkpoint import load_model, save_model
from kpn_core.cli import main
from kpn_core.config import DEFAULT_CAMERA_DISTANCE, DEFAULT_FOV_DEG
from kpn_core.data import PairDataset
from kpn_core.dataset import load_dataset
from kpn_core.dataset_writer import DatasetWriter, view_record
from kpn_core.eval import at_view_focal, evaluate, evaluate_predictions, landmark_predictions
from kpn_core.geometry import intrinsics_from_fov, look_at
from kpn_core.metrics import (
    keypoint_coverage,
    keypoint_spread_3d,
    mask_box,
    pair_rotation_errors_deg,
    rotation_error_summary,
    rotation_errors_deg,
    summarize_errors,
)
from kpn_core.predict import Detector

SIZE = SMALL_SIZE
OBJECTS, VIEWS_PER_OBJECT, LANDMARKS = 3, 4, 8


def make_dataset(root, size: int = SIZE, seed: int = 0):
    """Random images with exact cameras and landmarks: views (0, 1) and (2, 3) of each object pair up."""
    rng = np.random.default_rng(seed)
    K = intrinsics_from_fov(DEFAULT_FOV_DEG, size, size).numpy()
    meta = {
        "image_size": [size, size],
        "category": "test",
        "source": "render",
        "landmark_names": [f"l{i}" for i in range(LANDMARKS)],
    }
    with DatasetWriter(root, meta) as w:
        for o in range(OBJECTS):
            landmarks = rng.uniform(-1, 1, (LANDMARKS, 3))
            ids = []
            for v in range(VIEWS_PER_OBJECT):
                d = rng.normal(size=3)
                d[2] = abs(d[2]) + 0.2  # upper hemisphere, never straight down
                eye = DEFAULT_CAMERA_DISTANCE * d / np.linalg.norm(d)
                T = look_at(
                    torch.tensor(eye),
                    torch.zeros(3, dtype=torch.float64),
                    torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64),
                )
                vid = f"o{o}v{v}"
                rel = w.write_image(f"images/{vid}.png", rng.integers(0, 256, (size, size, 3), dtype=np.uint8))
                w.add_view(view_record(vid, rel, None, K, T.numpy(), f"obj{o}", landmarks))
                ids.append(vid)
            w.add_pair(ids[0], ids[1])
            w.add_pair(ids[2], ids[3])
    return load_dataset(root)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("data") / "test")


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """A tiny real render: 2 procedural cars, 3 pairs each, 32 px."""
    from kpn_core.render import render_dataset

    root = tmp_path_factory.mktemp("render") / "cars"
    render_dataset(
        root, category="car", models=2, pairs_per_model=3, size=SIZE, seed=1, backgrounds="none", progress=False
    )
    return load_dataset(root)


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    return save_model(tmp_path_factory.mktemp("run") / "model", small_model(), info={"step": 7})


# ----------------------------------------------------------------------------- metric oracles


def test_pair_rotation_error_equals_scipy_angle():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(5, 10, 3)) + [0, 0, 7]
    R_true = Rotation.random(5, random_state=2).as_matrix()
    R_off = Rotation.from_rotvec(rng.normal(size=(5, 3)) * 0.4)
    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, :3, :3] = R_true
    # Points that moved by R_off * R_true: the estimate is off by exactly R_off.
    b = np.einsum("pij,pnj->pni", R_off.as_matrix() @ R_true, a) + rng.normal(size=(5, 1, 3))
    np.testing.assert_allclose(pair_rotation_errors_deg(a, b, T), np.degrees(R_off.magnitude()), atol=1e-8)
    b_exact = np.einsum("pij,pnj->pni", R_true, a)
    assert pair_rotation_errors_deg(a, b_exact, T).max() < 1e-6


def test_rotation_error_summary_closed_form_and_auc_integral():
    e = np.array([0.0, 10.0, 20.0, 100.0])
    s = rotation_error_summary(e)
    assert s["mean"] == 32.5 and s["median"] == 15.0 and s["max"] == 100.0
    assert s["acc_5"] == 0.25 and s["acc_15"] == 0.5 and s["acc_30"] == 0.75 and s["over_90"] == 0.25
    rng = np.random.default_rng(3)
    e = rng.exponential(8.0, 500)
    s = rotation_error_summary(e)
    for t in (5, 10, 30):  # area under the empirical accuracy curve, integrated numerically
        x = np.linspace(0, t, 20001)
        acc = (e[None, :] <= x[:, None]).mean(axis=1)
        assert s[f"auc_{t}"] == pytest.approx(np.trapezoid(acc, x) / t, abs=1e-3)
    with pytest.raises(ValueError, match="no rotation errors"):
        rotation_error_summary(np.zeros(0))


def test_3d_se_matches_naive_loop():
    rng = np.random.default_rng(4)
    objects = ["a"] * 5 + ["b"] * 3 + ["c"] * 1 + ["d"] * 2  # "c" has one view: skipped
    pts = rng.normal(size=(len(objects), 6, 3))
    got = keypoint_spread_3d(pts, objects)
    spreads = []
    for o in ("a", "b", "d"):
        rows = [i for i, x in enumerate(objects) if x == o]
        for k in range(6):
            total = 0.0
            for axis in range(3):
                total += np.var([pts[i, k, axis] for i in rows], ddof=1)
            spreads.append(math.sqrt(total))
    assert got["3d_se"] == pytest.approx(np.mean(spreads), rel=1e-12)
    assert got["objects"] == 3 and got["views"] == 10
    assert keypoint_spread_3d(pts[:1], objects[:1])["3d_se"] is None


def test_nearest_keypoint_distances_match_scipy_kdtree():
    from scipy.spatial import cKDTree

    from kpn_core.metrics import nearest_keypoint_distances

    pts = np.random.default_rng(3).normal(size=(5, 12, 3))
    got = nearest_keypoint_distances(pts)
    want = np.stack([cKDTree(p).query(p, k=2)[0][:, 1] for p in pts])  # k=2: the point itself, then its neighbour
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert nearest_keypoint_distances(np.array([[0.0, 0, 0], [3.0, 4.0, 0]])).tolist() == [5.0, 5.0]
    with pytest.raises(ValueError, match="at least 2"):
        nearest_keypoint_distances(np.zeros((1, 3)))


def test_mask_box_matches_opencv():
    rng = np.random.default_rng(7)
    for _ in range(20):
        mask = np.zeros((40, 50), np.uint8)
        pts = rng.integers(0, [50, 40], size=(5, 2)).astype(np.int32)
        cv2.fillConvexPoly(mask, cv2.convexHull(pts), 1)
        assert mask_box(mask.astype(bool)) == tuple(cv2.boundingRect(mask))
    with pytest.raises(ValueError, match="empty"):
        mask_box(np.zeros((4, 4), bool))


def test_keypoint_coverage_closed_form():
    box = (10, 20, 40, 10)  # pixels 10..49 x 20..29
    uv = np.array([[9.5, 20.0], [49.4, 29.4], [30.0, 25.0], [60.0, 25.0]])  # near the edges, inside; one 10 px out
    got = keypoint_coverage(uv, box)
    assert got["in_box"] == 0.75
    assert got["extent_u"] == pytest.approx((60.0 - 9.5) / 40) and got["extent_v"] == pytest.approx(9.4 / 10)
    assert keypoint_coverage(np.array([[9.4, 25.0]]), box)["in_box"] == 0.0  # the box's area ends at x0 - 0.5
    mask = np.zeros((40, 70), bool)
    mask[20:30, 10:50] = True
    mask[25, 30] = False  # a hole under the third point
    assert keypoint_coverage(uv, box, mask)["in_mask"] == 0.5  # the two edge points round onto the mask
    assert keypoint_coverage(np.array([[-3.0, 5.0]]), box, mask)["in_mask"] == 0.0  # outside the image


@pytest.mark.parametrize("which", ["dataset", "rendered"])
def test_ground_truth_keypoints_score_zero(which, request):
    """The landmarks, projected with the true cameras, go through the metric path with ~0 error and ~0 3D-SE."""
    dataset = request.getfixturevalue(which)
    views = list(dataset.views)
    result = evaluate_predictions(dataset, landmark_predictions(dataset, views))
    m = result.metrics
    assert m["pairs"] == len(dataset.pairs) and m["views"] == len(views)
    assert m["rotation_error_deg"]["max"] < 1e-5
    assert m["3d_se"] < 1e-9 and m["3d_se_detail"]["views"] == len(views)
    assert m["orientation_accuracy"] == 1.0
    # At another network size the same holds (intrinsics follow the resize).
    m = evaluate_predictions(dataset, landmark_predictions(dataset, views, size=2 * SIZE)).metrics
    assert m["rotation_error_deg"]["max"] < 1e-5 and m["3d_se"] < 1e-9


def test_at_view_focal_moves_only_views_through_another_lens(dataset):
    """A view at the training lens keeps its depths; one at twice the focal length is twice as far, same relief."""
    views = list(dataset.views)
    preds = landmark_predictions(dataset, views)
    K_model = preds.K[0]
    preds.K = preds.K.copy()
    preds.K[1, :2, :2] *= 2
    moved = at_view_focal(preds, K_model)
    np.testing.assert_allclose(moved.z[0], preds.z[0])
    assert moved.z[1].mean() == pytest.approx(2 * preds.z[1].mean())
    np.testing.assert_allclose(moved.z[1] - moved.z[1].mean(), preds.z[1] - preds.z[1].mean(), atol=1e-12)
    np.testing.assert_array_equal(moved.uv, preds.uv)


def test_noisy_keypoints_and_the_90_degree_cut(dataset):
    """3D-SE grows with noise like its definition, and a flipped view leaves the 3D-SE set."""
    views = list(dataset.views)
    preds = landmark_predictions(dataset, views)
    rng = np.random.default_rng(5)
    sigma = 0.02
    preds.z = preds.z + rng.normal(scale=sigma, size=preds.z.shape)  # noise along the camera axis only
    m = evaluate_predictions(dataset, preds).metrics
    # Each object-frame position moves by N(0, sigma^2) along one direction: spread ~ sigma.
    assert 0.5 * sigma < m["3d_se"] < 1.5 * sigma
    assert 0 < m["rotation_error_deg"]["median"] < 5

    flipped = landmark_predictions(dataset, views)
    i = views.index("o1v3")
    uv = flipped.uv[i]
    flipped.uv[i] = 2 * uv.mean(axis=0) - uv  # 180 degrees about the viewing axis
    flipped.flag[i] = 1 - flipped.flag[i]
    result = evaluate_predictions(dataset, flipped)
    bad = result.pairs.index(("o1v2", "o1v3"))
    assert result.errors_deg[bad] > 90
    assert result.metrics["3d_se_detail"]["views"] == len(views) - 2  # both views of the failed pair
    assert result.metrics["3d_se"] < 1e-9
    assert result.metrics["orientation_accuracy"] == pytest.approx(1 - 1 / len(views))
    # The split by flags: every pair with o1v3 has a wrong flag; the others are exact.
    right = result.metrics["rotation_error_deg_flags_right"]
    with_wrong_flag = sum("o1v3" in p for p in result.pairs)
    assert right["share"] == pytest.approx(1 - with_wrong_flag / len(result.pairs))
    assert right["max"] < 1e-3 and right["over_90"] == 0


# ----------------------------------------------------------------------------- evaluation of a model


def test_evaluate_uses_the_inference_path_of_predict(dataset):
    model = small_model()
    result = evaluate(model, dataset, batch_size=5, progress=False, workers=0)
    det = Detector(model, precision="fp32")  # evaluate's default: the exact reference path
    for k in (0, 7):
        vid = result.predictions.view_ids[k]
        img = cv2.cvtColor(cv2.imread(str(dataset.views[vid].image)), cv2.COLOR_BGR2RGB)
        np.testing.assert_allclose(result.predictions.uv[k], det(img).uv_model, atol=1e-4)
    # Training's validation figure is the same measurement as kpn eval's.
    val = rotation_errors_deg(model, PairDataset(dataset, size=SIZE), torch.device("cpu"), batch_size=4)
    np.testing.assert_allclose(val, result.errors_deg, atol=1e-3)
    # ... and so is its summary: with an even number of pairs the median is the mean of the
    # two middle errors (torch.median, once used by training, takes the lower one).
    assert len(val) % 2 == 0 and np.sort(val)[len(val) // 2 - 1] < np.sort(val)[len(val) // 2] - 0.01
    summary, rot = summarize_errors(val), result.metrics["rotation_error_deg"]
    assert summary == {
        "pairs": len(val),
        "mean_deg": pytest.approx(rot["mean"], abs=1e-3),
        "median_deg": pytest.approx(rot["median"], abs=1e-3),
    }


def test_cli_eval_writes_report(rendered, model_file, tmp_path, capsys):
    dataset = rendered
    out = tmp_path / "report"
    base = ["eval", "--ckpt", str(model_file), "--data", str(dataset.root), "--out", str(out), "--no-progress"]
    rc = main([*base, "--batch", "4", "--grid", "5"])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["pairs"] == len(dataset.pairs) and m["keypoints"] == 6 and m["model"]["info"] == {"step": 7}
    r = m["rotation_error_deg"]
    ref = evaluate(load_model(model_file)[0], dataset, batch_size=4, progress=False, workers=0).metrics  # the library
    assert r == pytest.approx(ref["rotation_error_deg"], abs=1e-9)
    assert (m["orientation_accuracy"], m["3d_se"]) == (ref["orientation_accuracy"], pytest.approx(ref["3d_se"]))
    assert m["model"]["config"]["image_size"] == SIZE
    hist = cv2.imread(str(out / "errors_hist.png"))
    grid = cv2.imread(str(out / "keypoints_grid.png"))
    assert hist is not None and hist.shape[1] > 300
    assert grid is not None and grid.shape[1] > 5 * 128  # five tiles enlarged to 128 px
    with open(out / "pairs.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(dataset.pairs) and {(x["a"], x["b"]) for x in rows} == set(dataset.pairs)
    assert np.mean([float(x["rotation_error_deg"]) for x in rows]) == pytest.approx(r["mean"], abs=1e-3)
    summary = capsys.readouterr().out
    assert f"{len(dataset.pairs)} pairs" in summary and "metrics.json" in summary
    # An existing report is not overwritten without --force.
    assert main(base) == 2
    assert "--force" in capsys.readouterr().err
    assert main([*base, "--force", "--max-pairs", "2"]) == 0
    assert json.loads((out / "metrics.json").read_text())["pairs"] == 2
    # --onet-mirror: the flags of the mirror-averaged O-Net, recorded with the inference settings
    assert main([*base, "--force", "--onet-mirror"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    mirrored = evaluate(load_model(model_file)[0], dataset, progress=False, workers=0, onet_mirror=True).metrics
    assert m["inference"]["onet_mirror"] is True and m["orientation_accuracy"] == mirrored["orientation_accuracy"]
    assert m["rotation_error_deg"] == pytest.approx(mirrored["rotation_error_deg"], abs=1e-9)


def test_cli_eval_defaults_equal_the_library_defaults():
    import argparse
    import inspect

    from kpn_core.cli import eval as cli_eval
    from kpn_core.report import write_report

    args = cli_eval.add_parser(argparse.ArgumentParser().add_subparsers()).parse_args(
        ["--ckpt", "m", "--data", "d", "--out", "o"]
    )
    lib = inspect.signature(evaluate).parameters
    assert (args.device, args.batch, args.precision, args.workers) == tuple(
        lib[k].default for k in ("device", "batch_size", "precision", "workers")
    )
    assert args.grid == inspect.signature(write_report).parameters["grid"].default


def test_cli_eval_bad_data_exit_2(model_file, tmp_path, capsys):
    assert (
        main(["eval", "--ckpt", str(model_file), "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "r")]) == 2
    )
    assert "nope" in capsys.readouterr().err


def test_object_pose_error_is_zero_for_keypoints_that_are_the_template(tmp_path):
    """Oracle: one object's landmarks as keypoints and as the template give object poses equal to the truth."""
    from helpers import write_tiny_dataset

    from kpn_core.config import ModelConfig
    from kpn_core.eval import trust_metrics
    from kpn_core.model import KeypointNet
    from kpn_core.object_pose import template_to_info

    data = load_dataset(write_tiny_dataset(tmp_path / "one", objects=1, views=5, landmarks=6))
    views = list(data.views)
    preds = landmark_predictions(data, views)
    template = torch.from_numpy(data.views[views[0]].landmarks)
    model = KeypointNet(ModelConfig(image_size=16, channels=4, onet_channels=4, dilations=(1,), num_keypoints=6))
    pairs = list(data.pairs)
    errors = np.zeros(len(pairs))
    m = trust_metrics(model, template_to_info(template), data, preds, pairs, errors)
    assert m["object_pose_error_deg"]["median"] < 1e-4 and m["object_pose_error_deg"]["mean"] < 1e-4
    assert "confidence" not in m  # ground-truth "keypoints" have no maps to score
    # a wrong template (mirrored in x) gives large errors
    mirrored = template * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)
    bad = trust_metrics(model, template_to_info(mirrored), data, preds, pairs, errors)
    assert bad["object_pose_error_deg"]["median"] > 10


def test_evaluate_reports_object_pose_and_confidence_of_a_trained_model(tmp_path, capsys):
    from helpers import tiny_config, write_tiny_dataset

    from kpn_core.train import train

    data = write_tiny_dataset(tmp_path / "d")
    res = train(tiny_config(steps=6), data, tmp_path / "run", progress=False, threads=1)
    model, info = load_model(res.model_path)
    m = evaluate(model, data, info=info, progress=False, workers=0).metrics
    assert 0 <= m["object_pose_error_deg"]["median"] <= 180
    c = m["confidence"]
    assert c["calibrated"] is False and 0 <= c["pairs_confident"] <= 1
    json.dumps(m, allow_nan=False)
    assert main(["eval", "--ckpt", str(res.model_path), "--data", str(data), "--out", str(tmp_path / "rep"),
                 "--no-progress", "--workers", "0"]) == 0  # fmt: skip
    assert "object pose from one view" in capsys.readouterr().out
