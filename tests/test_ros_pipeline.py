"""The node's ROS-free parts: parameters, newest-frame slot, reference tracking, statistics."""
from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kpn_core.predict import Prediction
from kpn_ros import config
from kpn_ros.pipeline import LatestSlot, ReferenceTracker
from kpn_ros.stats import FrameStats

# ----------------------------------------------------------------------------- parameters


def test_node_config_defaults_equal_declared_defaults(tmp_path):
    model = tmp_path / "m.safetensors"
    model.write_bytes(b"")
    cfg = config.parse_config({"model": str(model)})
    declared = config.default_values()
    field_of = {"image_qos.reliability": "image_reliability", "image_qos.depth": "image_depth",
                "output_qos.reliability": "output_reliability", "output_qos.depth": "output_depth"}
    dataclass_defaults = {f.name: f.default for f in dataclasses.fields(config.NodeConfig)}
    for name, default in declared.items():
        if name == "model":
            continue
        field = field_of.get(name, name)
        assert getattr(cfg, field) == default == dataclass_defaults[field], name
    assert cfg.model == model


@pytest.mark.parametrize(
    "name, value, match",
    [
        ("device", "gpu", "parameter device: expected cpu, cuda or cuda:N, got 'gpu'"),
        ("device", "cuda:x", "parameter device"),
        ("reference", "last", "parameter reference: expected one of previous, first, got 'last'"),
        ("crop", "middle", "parameter crop: expected center, full or x0,y0,w,h"),
        ("crop", "0,0,0,10", "parameter crop"),
        ("image_qos.reliability", "fast", "parameter image_qos.reliability"),
        ("image_qos.depth", 0, "parameter image_qos.depth: must be at least 1, got 0"),
        ("output_qos.depth", -3, "parameter output_qos.depth"),
        ("num_threads", -1, "parameter num_threads"),
        ("diagnostics_period", 0.0, "parameter diagnostics_period"),
        ("camera_info_matrix", "r", "parameter camera_info_matrix"),
        ("object_size", -0.5, "parameter object_size: must be >= 0 metres"),
        (
            "model",
            "/definitely/not/here.safetensors",
            "parameter model: /definitely/not/here.safetensors: no such file",
        ),
    ],
)
def test_parse_config_names_the_bad_parameter(tmp_path, name, value, match):
    model = tmp_path / "m.safetensors"
    model.write_bytes(b"")
    with pytest.raises(ValueError, match=match):
        config.parse_config({"model": str(model), name: value})


def test_missing_default_model_is_one_clear_error(monkeypatch, tmp_path):
    monkeypatch.setattr(config, "SHIPPED_MODEL", tmp_path / "absent.safetensors")
    with pytest.raises(ValueError, match="not set and kpn_core ships no default model .*pass -p model:=PATH"):
        config.resolve_model("")


def test_parse_crop():
    assert config.parse_crop("center", 480, 640) is None
    assert config.parse_crop("full", 480, 640) == (0, 0, 640, 480)
    assert config.parse_crop(" -10, 20 ,300,200", 480, 640) == (-10, 20, 300, 200)


# ----------------------------------------------------------------------------- newest-frame slot


def test_latest_slot_keeps_only_the_newest_and_counts_replacements():
    slot: LatestSlot[int] = LatestSlot()
    assert slot.put(1) is False
    assert slot.put(2) is True  # 1 was never taken: dropped
    assert slot.take(timeout=0) == 2
    assert slot.take(timeout=0) is None
    assert slot.put(3) is False


def test_latest_slot_wakes_a_waiting_taker_and_close_releases_it():
    slot: LatestSlot[str] = LatestSlot()
    got = []
    t = threading.Thread(target=lambda: got.append(slot.take(timeout=5)))
    t.start()
    time.sleep(0.05)
    slot.put("frame")
    t.join(2)
    assert got == ["frame"]
    t = threading.Thread(target=lambda: got.append(slot.take(timeout=5)))
    t.start()
    time.sleep(0.05)
    start = time.monotonic()
    slot.close()
    t.join(2)
    assert got == ["frame", None] and time.monotonic() - start < 1 and slot.closed


# ----------------------------------------------------------------------------- reference tracking


def prediction(points: np.ndarray) -> Prediction:
    n = len(points)
    return Prediction(
        uv=np.zeros((n, 2)),
        z=points[:, 2],
        points_cam=points,
        flag=0,
        K=np.eye(3),
        intrinsics_source="given",
        crop=(0, 0, 1, 1),
        depth_scale=1.0,
        image_size=(1, 1),
        uv_model=np.zeros((n, 2)),
    )


def rigid(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def moved(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


P0 = np.random.default_rng(1).normal(size=(10, 3)) + [0.0, 0.0, 7.0]
T01 = rigid([0.1, -0.2, 0.05], [0.3, 0.0, -0.2])
T12 = rigid([0.0, 0.3, 0.0], [-0.1, 0.2, 0.1])
P1, P2 = moved(P0, T01), moved(moved(P0, T01), T12)


def test_reference_previous_gives_frame_to_frame_motion():
    tr = ReferenceTracker("previous")
    T, C = tr.update(prediction(P0))
    np.testing.assert_array_equal(T, np.eye(4))
    np.testing.assert_array_equal(C, np.zeros((6, 6)))
    np.testing.assert_allclose(tr.update(prediction(P1))[0], T01, atol=1e-9)
    np.testing.assert_allclose(tr.update(prediction(P2))[0], T12, atol=1e-9)


def test_reference_first_gives_motion_since_the_first_frame_and_reset_restarts():
    tr = ReferenceTracker("first")
    tr.update(prediction(P0))
    np.testing.assert_allclose(tr.update(prediction(P1))[0], T01, atol=1e-9)
    np.testing.assert_allclose(tr.update(prediction(P2))[0], T12 @ T01, atol=1e-9)
    tr.reset()
    np.testing.assert_array_equal(tr.update(prediction(P2))[0], np.eye(4))
    np.testing.assert_allclose(tr.update(prediction(P1))[0], np.linalg.inv(T12), atol=1e-9)


def test_reference_covariance_grows_with_the_residual_and_nan_is_rejected():
    tr = ReferenceTracker("first")
    tr.update(prediction(P0))
    _, C_exact = tr.update(prediction(P1))
    noisy = P1 + np.random.default_rng(2).normal(scale=0.05, size=P1.shape)
    _, C_noisy = tr.update(prediction(noisy))
    assert np.abs(C_exact).max() < 1e-20 and np.all(np.diag(C_noisy) > 1e-6)
    bad = P1.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        tr.update(prediction(bad))
    np.testing.assert_allclose(tr.update(prediction(P1))[0], T01, atol=1e-9)  # reference unchanged
    with pytest.raises(ValueError, match="'previous' or 'first'"):
        ReferenceTracker("last")


# ----------------------------------------------------------------------------- statistics


def test_frame_stats_rates_latencies_and_counts_on_a_fake_clock():
    st = FrameStats(start=0.0, window=2.0)
    lat = np.random.default_rng(3).uniform(0.01, 0.1, size=60)
    for i in range(60):  # 30 Hz for 2 s, every other frame processed
        t = i / 30
        st.frame_received(t, replaced=(i % 2 == 1))
        if i % 2 == 0:
            st.frame_processed(t + 0.01, latency=lat[i], processing=0.005)
    st.message_rejected(1.0, "image")
    st.message_rejected(1.5, "camera_info")
    s = st.summary(now=2.0)
    assert s["input_rate_hz"] == pytest.approx(30.0, abs=0.6)
    assert s["processing_rate_hz"] == pytest.approx(15.0, abs=0.6)
    kept = lat[0::2]  # all processed frames are inside the 2 s window
    np.testing.assert_allclose(s["latency_p95_ms"], np.percentile(kept, 95) * 1e3)
    np.testing.assert_allclose(s["latency_p50_ms"], np.percentile(kept, 50) * 1e3)
    assert (s["frames_received"], s["frames_processed"], s["frames_dropped"]) == (60, 30, 30)
    assert (s["messages_rejected"], s["rejected_image"], s["rejected_camera_info"]) == (2, 1, 1)
    later = st.summary(now=10.0)  # the window has emptied; totals remain
    assert later["input_rate_hz"] == 0 and np.isnan(later["latency_p50_ms"]) and later["frames_received"] == 60
    assert later["rejected_in_window"] == 0
