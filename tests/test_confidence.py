"""Confidence model (kpn_core.confidence): logistic fit, AUROC, threshold, serialisation."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from kpn_core.confidence import (
    OBJECT_FEATURES,
    UNCALIBRATED,
    ConfidenceModel,
    auroc,
    balanced_threshold,
    budget_threshold,
    calibrate,
    calibration_error,
    confidence_features,
    fit_logistic,
)


def test_auroc_equals_the_pairwise_count():
    rng = np.random.default_rng(0)
    pos, neg = rng.normal(1.0, size=40), rng.normal(size=30)
    pos[:3] = neg[:3]  # ties count one half
    brute = np.mean([(p > n) + 0.5 * (p == n) for p in pos for n in neg])
    assert auroc(pos, neg) == pytest.approx(brute)
    assert auroc(np.array([2.0]), np.array([1.0])) == 1.0


def test_logistic_fit_recovers_the_generating_weights():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(4000, 2))
    w_true, b_true = np.array([2.0, -1.0]), 0.0
    y = (rng.uniform(size=4000) < 1 / (1 + np.exp(-(x @ w_true + b_true)))).astype(float)
    w, b = fit_logistic(x, y, l2=0.0)
    np.testing.assert_allclose(w, w_true, atol=0.25)
    assert abs(b - b_true) < 0.2
    with pytest.raises(ValueError, match="both classes"):
        fit_logistic(x, np.ones(4000))


def test_logistic_fit_with_a_floor_recovers_the_generating_curve():
    rng = np.random.default_rng(5)
    x = rng.normal(size=(6000, 1))
    p_true = 0.5 + 0.5 / (1 + np.exp(-(3.0 * x[:, 0] + 1.0)))  # never below a coin toss
    y = (rng.uniform(size=6000) < p_true).astype(float)
    w, b = fit_logistic(x, y, l2=0.0, balanced=False, floor=0.5)
    assert abs(w[0] - 3.0) < 0.5 and abs(b - 1.0) < 0.3
    # without the floor the same data make the curve fall to 0 where the truth stays at 0.5
    w0, b0 = fit_logistic(x, y, l2=0.0, balanced=False)
    low = x[:, 0] < -2.0
    assert 1 / (1 + np.exp(-(w0[0] * x[low, 0] + b0))).mean() < 0.4 < p_true[low].mean() - 0.05
    with pytest.raises(ValueError, match="floor"):
        fit_logistic(x, y, floor=1.0)

    # the fit is where an independently written floored likelihood is stationary (its gradient exact)
    def nll(theta, floor=0.3):
        p = floor + (1 - floor) / (1 + np.exp(-(x[:200, 0] * theta[0] + theta[1])))
        return -np.mean(y[:200] * np.log(p) + (1 - y[:200]) * np.log(1 - p))

    wf, bf = fit_logistic(x[:200], y[:200], l2=0.0, balanced=False, floor=0.3)
    theta = np.array([wf[0], bf])
    eps = 1e-6
    grad = [(nll(theta + d) - nll(theta - d)) / (2 * eps) for d in np.eye(2) * eps]
    np.testing.assert_allclose(grad, 0.0, atol=1e-4)


def test_calibration_error_of_a_calibrated_and_of_an_overconfident_score():
    rng = np.random.default_rng(6)
    p = rng.uniform(size=20000)
    y = rng.uniform(size=20000) < p
    assert calibration_error(p, y) < 0.02
    # closed form for the hard 0/1 score: E|1[p > 0.5] - p| = 1/4
    assert calibration_error(np.where(p > 0.5, 1.0, 0.0), y) == pytest.approx(0.25, abs=0.02)


def test_calibrated_flag_score_matches_the_share_of_right_flags():
    # 95% of the flags right, as on renders: small margins a coin toss and a bit, large ones sure
    rng = np.random.default_rng(7)
    pos, neg = _features(rng, 1500, True), _features(rng, 300, False)
    m = pos["log_onet_margin"]
    p_right = 0.5 + 0.5 / (1 + np.exp(-(2.5 * m + 6.0)))
    right = rng.uniform(size=len(m)) < p_right
    model = calibrate(pos, right, neg)
    flag = model.scores({k: torch.from_numpy(v) for k, v in pos.items()})["flag_score"].numpy()
    assert model.flag_floor == 0.5 and flag.min() >= 0.5
    assert calibration_error(flag, right) < 0.03
    low = m < np.quantile(m, 0.05)  # the flip-prone views: right about 60% of the time, and scored so
    assert abs(flag[low].mean() - right[low].mean()) < 0.1
    assert flag[low].mean() < flag[~low].mean() - 0.2


def test_files_calibrated_before_the_floor_keep_their_scores():
    info = UNCALIBRATED.to_info()["confidence"] | {"flag_weight": 2.0, "flag_bias": 1.0}
    del info["flag_floor"]
    old = ConfidenceModel.from_info({"confidence": info})
    assert old.flag_floor == 0.0
    s = old.scores({k: torch.tensor([-3.0]) for k in (*OBJECT_FEATURES, "log_onet_margin")})
    assert float(s["flag_score"]) == pytest.approx(1 / (1 + math.exp(5.0)))
    with pytest.raises(ValueError, match="flag_floor"):
        ConfidenceModel.from_info({"confidence": info | {"flag_floor": 1.5}})


def test_balanced_threshold_separates_separable_scores():
    pos, neg = np.array([0.7, 0.8, 0.9]), np.array([0.1, 0.2, 0.65])
    t = balanced_threshold(pos, neg)
    assert 0.65 < t <= 0.7


def test_budget_threshold_lets_the_budgeted_share_of_negatives_through_and_no_more():
    rng = np.random.default_rng(3)
    pos, neg = rng.normal(1.0, size=200), rng.normal(size=100)  # distinct scores
    top = np.sort(neg)[::-1]
    for rate in (0.0, 0.02, 0.05, 0.2):
        t = budget_threshold(pos, neg, rate)
        k = int(np.floor(rate * len(neg) + 1e-9))  # closed form: at most the k highest negatives may pass
        assert (neg >= t).mean() <= rate
        assert (pos >= t).mean() == (pos > top[k]).mean()  # all the recall the budget allows
    # a budget above the balanced threshold's own rate does not lower recall below it
    tb = balanced_threshold(pos, neg)
    assert (pos >= budget_threshold(pos, neg, (neg >= tb).mean())).mean() >= (pos >= tb).mean()
    with pytest.raises(ValueError, match="budget"):
        budget_threshold(pos, neg, 1.0)


def test_calibrate_with_a_false_positive_budget_keeps_to_it():
    rng = np.random.default_rng(4)
    pos, neg = _features(rng, 300, True), _features(rng, 300, False)
    flag_right = np.ones(300, bool)
    balanced = calibrate(pos, flag_right, neg)
    strict = calibrate(pos, flag_right, neg, max_false_positive_rate=0.01)
    scores = strict.scores({k: torch.from_numpy(v) for k, v in neg.items()})["confidence"].numpy()
    assert (scores >= strict.threshold).mean() <= 0.01
    assert strict.threshold >= balanced.threshold
    assert strict.calibration["threshold_rule"] == "false-positive rate <= 0.01"
    assert balanced.calibration["threshold_rule"] == "balanced"


def _features(rng, n, obj: bool) -> dict[str, np.ndarray]:
    # objects: peaky maps, small template residual, depth near the camera distance
    shift = 0.0 if obj else 1.5
    return {
        "log_map_spread": rng.normal(-3.0 + shift, 0.4, n),
        "log_template_rms": rng.normal(-2.5 + shift, 0.4, n),
        "log_depth_ratio_sq": rng.normal(-6 + 2 * shift, 1.0, n),
        "log_onet_margin": rng.normal(-1.5, 1.0, n),
    }


def test_calibrate_separates_objects_from_photos_and_punishes_small_margins():
    rng = np.random.default_rng(2)
    pos, neg = _features(rng, 300, True), _features(rng, 300, False)
    flag_right = pos["log_onet_margin"] + rng.normal(0, 0.5, 300) > -2.5  # flips where the margin is small
    model = calibrate(pos, flag_right, neg)
    assert model.calibration["auroc"] > 0.95
    scores = model.scores({k: torch.from_numpy(v) for k, v in pos.items()})
    assert model.flag_weight > 0  # a larger margin is more trustworthy
    small = pos["log_onet_margin"] < -3.0
    assert scores["flag_score"][torch.from_numpy(small)].mean() < scores["flag_score"][torch.from_numpy(~small)].mean()
    for v in scores.values():
        assert ((v >= 0) & (v <= 1)).all()
    # the stored form is strict JSON and round-trips
    text = json.dumps(model.to_info(), allow_nan=False)
    again = ConfidenceModel.from_info(json.loads(text))
    s2 = again.scores({k: torch.from_numpy(v) for k, v in pos.items()})
    torch.testing.assert_close(s2["confidence"], scores["confidence"])


def test_model_without_onet_has_flag_score_one_and_strict_json():
    rng = np.random.default_rng(3)
    pos, neg = _features(rng, 50, True), _features(rng, 50, False)
    model = calibrate(pos, np.ones(50, bool), neg, has_onet=False)
    assert model.flag_bias is None
    json.dumps(model.to_info(), allow_nan=False)
    s = model.scores({k: torch.from_numpy(v) for k, v in pos.items()})
    assert torch.all(s["flag_score"] == 1.0)


def test_uncalibrated_and_malformed_info():
    assert ConfidenceModel.from_info({}) is UNCALIBRATED
    with pytest.raises(ValueError, match="malformed calibration"):
        ConfidenceModel.from_info({"confidence": {"object_weights": [1.0]}})
    bad = UNCALIBRATED.to_info()["confidence"] | {"feature_std": [0.0] * len(OBJECT_FEATURES)}
    with pytest.raises(ValueError, match="malformed calibration"):
        ConfidenceModel.from_info({"confidence": bad})


def test_features_of_keypoints_that_fit_the_template():
    """Keypoints that are a rigid motion of the template give a tiny template residual."""
    from kpn_core.geometry import intrinsics_from_fov, project

    S = 32
    K = intrinsics_from_fov(20.0, S, S).double()
    template = torch.tensor(
        [[1.0, 0.4, 0.1], [-1.0, 0.4, 0.2], [0.0, -0.5, 0.6], [0.3, 0.0, -0.4]], dtype=torch.float64
    )
    cam = template + torch.tensor([0.0, 0.0, 7.0], dtype=torch.float64)
    uv = project(cam, K)[None]
    z = cam[:, 2][None]
    onet_uv = torch.tensor([[[20.0, 16.0], [12.0, 16.0]]])
    f = confidence_features(uv, z, torch.full((1, 4), 1.5), onet_uv, K, S, template, depth_offset=7.0)
    assert float(f["log_template_rms"]) < math.log(1e-3)
    assert float(f["log_onet_margin"]) == pytest.approx(math.log(8 / S + 1e-4))
    assert float(f["log_map_spread"]) == pytest.approx(math.log(1.5 / S + 1e-4))
    shuffled = confidence_features(
        uv[:, [1, 0, 3, 2]], z[:, [1, 0, 3, 2]], torch.full((1, 4), 1.5), onet_uv, K, S, template, 7.0
    )
    assert float(shuffled["log_template_rms"]) > float(f["log_template_rms"]) + 3


def test_cli_calibrates_and_checks_on_other_views(tmp_path, capsys):
    from helpers import tiny_config, write_tiny_dataset

    from kpn_core.calibrate import held_out_check
    from kpn_core.checkpoint import load_model
    from kpn_core.cli import main as kpn_main
    from kpn_core.photos import builtin_background_files
    from kpn_core.train import train

    data = write_tiny_dataset(tmp_path / "renders")
    other = write_tiny_dataset(tmp_path / "other", seed=7)
    base = train(tiny_config(steps=2), data, tmp_path / "run", progress=False, threads=1).model_path
    model, info = load_model(base)
    with pytest.raises(ValueError, match="not calibrated"):
        held_out_check(model, info, other, builtin_background_files()[:2])

    out = tmp_path / "calibrated.safetensors"
    args = ["calibrate", str(base), "--data", str(data), "--out", str(out), "--crops-per-photo", "2"]
    assert kpn_main([*args, "--check-data", str(data)]) == 0
    report = json.loads(capsys.readouterr().out)
    held = report["held_out"]
    # the check on the calibration views themselves sees the same views and the same flags
    assert held["views"] == report["views"] and held["flag_accuracy"] == report["flag_accuracy"]
    assert held["threshold"] == report["threshold"] and 0.0 <= held["auroc"] <= 1.0
    assert held["photo_crops"] == report["photo_crops"]  # same photos, other crops (seed + 1)
    model, info = load_model(out)
    assert "note" not in info
    again = held_out_check(model, info, other, builtin_background_files(), crops_per_photo=2)
    assert again["views"] == 12  # the other dataset: 3 objects x 4 views
    assert kpn_main(args) == 2 and "exists" in capsys.readouterr().err  # a model file is never overwritten
    strict = tmp_path / "strict.safetensors"
    budget = ["calibrate", str(base), "--data", str(data), "--out", str(strict), "--crops-per-photo", "2"]
    assert kpn_main([*budget, "--max-false-positive-rate", "0"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["crops_over_threshold"] == 0.0 and report["threshold_rule"] == "false-positive rate <= 0"
    noted = tmp_path / "noted.safetensors"
    assert kpn_main([*args[:5], str(noted), *args[6:], "--note", "test cars: a tiny run"]) == 0
    assert load_model(noted)[1]["note"] == "test cars: a tiny run"
    bad = ["calibrate", str(base), "--data", str(data), "--out", str(tmp_path / "bad")]
    assert kpn_main([*bad, "--max-false-positive-rate", "1.5"]) == 2
    assert "--max-false-positive-rate" in capsys.readouterr().err


def test_cli_calibrates_with_the_onet_of_another_run(tmp_path, capsys):
    """``kpn calibrate --onet``: the copy has MODEL's keypoint network and FILE's O-Net exactly,
    says where its O-Net came from, and its confidence is fitted to that O-Net's flags."""
    import dataclasses

    from helpers import tiny_config, write_tiny_dataset

    from kpn_core.checkpoint import load_model
    from kpn_core.cli import main as kpn_main
    from kpn_core.train import train

    data = write_tiny_dataset(tmp_path / "renders")
    base = train(tiny_config(steps=2), data, tmp_path / "run", progress=False, threads=1).model_path
    onet_run = train(tiny_config(steps=4, seed=5, onet_only=True), data, tmp_path / "onet", progress=False, threads=1)
    out = tmp_path / "grafted.safetensors"
    args = ["calibrate", str(base), "--data", str(data), "--out", str(out), "--crops-per-photo", "2"]
    assert kpn_main([*args, "--onet", str(tmp_path / "onet")]) == 0
    report = json.loads(capsys.readouterr().out)
    grafted, info = load_model(out)
    keypoints, _ = load_model(base)
    onet, onet_info = load_model(onet_run.model_path)
    for name, t in grafted.state_dict().items():
        source = onet if name.startswith("onet.") else keypoints
        assert torch.equal(t, source.state_dict()[name]), name
    assert not torch.equal(grafted.onet.head.weight, keypoints.onet.head.weight)  # another O-Net indeed
    assert info["onet_from"] == {"file": str(onet_run.model_path), "step": 4, "val": onet_info["val"]}
    assert info["step"] == 2  # the keypoint network's own record stays
    # the confidence was fitted anew: its flag accuracy is the new O-Net's on these views
    from kpn_core.calibrate import held_out_check
    from kpn_core.photos import builtin_background_files

    check = held_out_check(grafted, info, data, builtin_background_files()[:2], crops_per_photo=2)
    assert check["flag_accuracy"] == report["flag_accuracy"]
    # an O-Net of another kind is refused in one line, and nothing is written
    other = train(tiny_config(steps=1, model=dataclasses.replace(tiny_config().model, onet_kind="classifier",
                                                                onet_widths=(4, 8))),
                  data, tmp_path / "classifier", progress=False, threads=1).model_path
    refused = tmp_path / "refused.safetensors"
    args = ["calibrate", str(base), "--data", str(data), "--out", str(refused), "--onet", str(other)]
    assert kpn_main(args) == 2
    assert "is not this model's" in capsys.readouterr().err and not refused.exists()
