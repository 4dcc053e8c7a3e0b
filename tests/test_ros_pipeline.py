"""The node's ROS-free parts: parameters, newest-frame slot, reference tracking, statistics."""

from __future__ import annotations

import dataclasses
import re
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kpn_core.pose import COV_FLOOR_ROTATION, COV_FLOOR_TRANSLATION
from kpn_core.predict import Prediction
from kpn_ros import config
from kpn_ros.pipeline import (
    InOrder,
    LatestSlot,
    ReferenceTracker,
    StampGate,
    flip_translation_covariance,
    pose_gate,
    scale_pose,
)
from kpn_ros.stats import FrameStats, estimate_stream_loss

# ----------------------------------------------------------------------------- parameters


def test_node_config_defaults_are_the_declared_defaults(tmp_path):
    model = tmp_path / "m.safetensors"
    model.write_bytes(b"")
    cfg = config.parse_config({"model": str(model)})
    dataclass_defaults = {f.name: f.default for f in dataclasses.fields(config.NodeConfig)}
    assert set(dataclass_defaults) == {p.field for p in config.PARAMETERS}  # one field per parameter, no more
    for p in config.PARAMETERS:
        if p.name == "model":
            continue
        assert getattr(cfg, p.field) == p.default == dataclass_defaults[p.field], p.name
        assert type(getattr(cfg, p.field)) is type(p.default), p.name
    assert cfg.model == model
    assert config.parse_config({}).model == config.SHIPPED_MODEL  # empty model: the shipped one


def test_shipped_parameter_file_lists_every_parameter_with_its_default():
    import yaml

    shipped = Path(config.__file__).parent / "config" / "keypoint_node.yaml"
    assert shipped.read_text() == config.params_yaml(), "regenerate: python -m kpn_ros.config > " + str(shipped)
    values = yaml.safe_load(shipped.read_text())["/**"]["ros__parameters"]
    flat = {}
    for k, v in values.items():
        if isinstance(v, dict):
            flat.update({f"{k}.{kk}": vv for kk, vv in v.items()})
        else:
            flat[k] = v
    assert flat == config.default_values()
    for p in config.PARAMETERS:  # every value is preceded by its description
        assert p.description.split()[0] in shipped.read_text()


@pytest.mark.parametrize(
    "name, match",
    [
        ("min_confidance", "unknown parameter 'min_confidance'; did you mean min_confidence?"),
        ("modle", "did you mean model?"),
        ("image_qos.reliabilty", "did you mean image_qos.reliability?"),
        ("use_compressed", "use_compressed no longer exists; use transport"),
        ("zzzz", "unknown parameter 'zzzz'; declared: model, device"),
    ],
)
def test_unknown_parameters_are_one_line_errors_naming_the_closest(name, match):
    with pytest.raises(ValueError, match=re.escape(match)) as e:
        config.check_known([name, "model"])
    assert "\n" not in str(e.value)
    config.check_known(
        ["model", "qos_overrides./image.subscription.reliability", "use_sim_time"], extra=["use_sim_time"]
    )  # these are fine


def test_params_file_without_a_value_is_named(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text("kpn:\n  ros__parameters:\n    model: m\n    image_qos:\n      depth:\n")
    assert config.params_file_error(str(f)) == (
        f"--params-file {f}: parameter image_qos.depth has no value (line 5); give it one or remove the line"
    )
    f.write_text("kpn:\n  ros__parameters:\n    model: m\n")
    assert config.params_file_error(str(f)) is None
    assert "no such file" in config.params_file_error(str(tmp_path / "absent.yaml")).lower()
    assert config.ros_args_error(["--ros-args", "--params-file", str(tmp_path / "absent.yaml")]).startswith(
        "--params-file"
    )


def test_empty_override_on_the_command_line_is_named():
    assert config.empty_override_error(["x", "--ros-args", "-p", "model:="]) == (
        "parameter model: empty value in '-p model:='; give a model path, or leave it out for the shipped model"
    )
    assert "parameter device: empty value" in config.empty_override_error(["--ros-args", "--param", "kpn:device:= "])
    assert config.empty_override_error(["--ros-args", "-p", "model:=a", "-r", "image:=/x"]) is None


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
        ("workers", 0, "parameter workers: must be at least 1, got 0"),
        ("diagnostics_period", 0.0, "parameter diagnostics_period"),
        ("time_jump_threshold", 0.0, "parameter time_jump_threshold: must be > 0"),
        ("min_image_size", 0, "parameter min_image_size: must be at least 1"),
        ("min_confidence", 1.5, "parameter min_confidence: must be <= 1"),
        ("min_flag_score", 1.2, r"parameter min_flag_score: must be in \[0, 1\], got 1.2"),
        ("min_flag_score", -0.1, "parameter min_flag_score: must be in"),
        ("loss_warn_share", 0.0, "parameter loss_warn_share: must be in"),
        ("transport", "theora", "parameter transport: expected one of raw, compressed, got 'theora'"),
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


@pytest.mark.parametrize(
    "workers, num_threads, device, cores, expected",
    [
        (1, 0, "cpu", 16, None),  # one worker keeps torch's default threads
        (2, 0, "cpu", 2, 1),  # two workers on 2 cores: one thread each
        (2, 0, "cpu", 16, 8),  # the cores shared out
        (3, 0, "cpu", 2, 1),  # more workers than cores: at least one thread each
        (2, 0, "cuda:0", 16, None),  # a GPU: torch's default
        (2, 4, "cpu", 2, 4),  # num_threads given: kept
    ],
)
def test_worker_plan(workers, num_threads, device, cores, expected):
    assert config.worker_plan(workers, num_threads, device, cores) == expected


def test_take_numbered_counts_takes_not_puts():
    slot: LatestSlot[str] = LatestSlot()
    slot.put("a")
    slot.put("b")  # replaces a: never taken, so it gets no number
    assert slot.take_numbered(timeout=0) == (0, "b")
    assert slot.take_numbered(timeout=0) is None
    slot.put("c")
    assert slot.take_numbered(timeout=0) == (1, "c")


def test_a_slot_for_two_workers_keeps_the_two_newest_and_gives_the_oldest_first():
    slot: LatestSlot[int] = LatestSlot(capacity=2)
    assert [slot.put(i) for i in (1, 2, 3)] == [False, False, True]  # 3 pushed out 1
    assert slot.take_numbered(timeout=0) == (0, 2)  # oldest kept first: stamps stay in order
    assert slot.put(4) is False  # room for one again
    assert [slot.take(timeout=0), slot.take(timeout=0), slot.take(timeout=0)] == [3, 4, None]
    slot.put(5)
    slot.close()
    assert slot.take(timeout=0) is None  # closed: nothing more, even what was kept
    with pytest.raises(ValueError, match="capacity must be at least 1"):
        LatestSlot(capacity=0)


def test_in_order_runs_sections_in_number_order_whatever_order_work_ends():
    in_order = InOrder()
    ran: list[int] = []
    # Number 0 computes longest and 3 shortest: the sections must still run 0, 1, 2, 3.
    def worker(number: int, compute_s: float) -> None:
        time.sleep(compute_s)
        with in_order.turn(number):
            ran.append(number)

    threads = [threading.Thread(target=worker, args=(n, 0.2 - 0.05 * n)) for n in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(5)
    assert ran == [0, 1, 2, 3]
    # A section that raises still passes the turn on; a number already taken is refused.
    with pytest.raises(RuntimeError), in_order.turn(4):
        raise RuntimeError("frame failed")
    with in_order.turn(5):
        ran.append(5)
    assert ran[-1] == 5
    with pytest.raises(ValueError, match="turn 2 was already taken"), in_order.turn(2):
        pass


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
    floor = np.r_[np.full(3, COV_FLOOR_TRANSLATION), np.full(3, COV_FLOOR_ROTATION)]
    np.testing.assert_allclose(C, np.diag(floor))  # the reference itself: identity, never a zero covariance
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
    floor = np.r_[np.full(3, COV_FLOOR_TRANSLATION), np.full(3, COV_FLOOR_ROTATION)]
    # An exact (or identical) pair gets the floor, not zero; noise raises it above.
    np.testing.assert_allclose(np.diag(C_exact), floor, rtol=1e-6)
    assert np.all(np.linalg.eigvalsh(C_exact) > 0) and np.all(np.diag(C_noisy) > 5 * floor)
    bad = P1.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        tr.update(prediction(bad))
    np.testing.assert_allclose(tr.update(prediction(P1))[0], T01, atol=1e-9)  # reference unchanged
    with pytest.raises(ValueError, match="'previous' or 'first'"):
        ReferenceTracker("last")


def test_covariance_grows_with_flip_risk():
    tr = ReferenceTracker("first")
    tr.update(prediction(P0))
    noisy = prediction(P1 + np.random.default_rng(2).normal(scale=0.05, size=P1.shape))
    _, C_sure = tr.update(noisy)
    T, C_risky = tr.update(dataclasses.replace(noisy, flag_score=0.7))
    rot_sure, rot_risky = np.sqrt(np.diag(C_sure)[3:]), np.sqrt(np.diag(C_risky)[3:])
    # flip risk 0.3: kpn_core's p pi^2 per rotation axis, and the translation term below
    np.testing.assert_allclose(np.diag(C_risky - C_sure)[3:], 0.3 * np.pi**2, rtol=1e-9)
    assert np.all(rot_risky > 10 * rot_sure)
    c = T[:3, :3] @ P0.mean(axis=0)
    np.testing.assert_allclose((C_risky - C_sure)[:3, :3], flip_translation_covariance(0.3, c)[:3, :3], rtol=1e-9)
    assert np.all(np.linalg.eigvalsh(C_risky) > 0)


def test_pose_gate_holds_back_low_confidence_then_flip_prone_frames():
    assert pose_gate(0.9, 0.95, 0.5, 0.0) is None
    assert pose_gate(0.9, 0.55, 0.5, 0.0) is None  # min_flag_score 0: the confidence alone gates
    assert pose_gate(0.9, 0.55, 0.5, 0.8) == "frames_flip_prone"
    assert pose_gate(0.4, 0.55, 0.5, 0.8) == "frames_low_confidence"  # counted once, as the first reason
    assert pose_gate(0.5, 0.8, 0.5, 0.8) is None  # thresholds are inclusive
    assert pose_gate(float("nan"), 1.0, 0.0, 0.0) == "frames_low_confidence"  # NaN never passes


def test_flip_translation_covariance_is_the_second_moment_of_a_random_180_degree_error():
    c = np.array([0.5, -1.0, 7.0])
    n = Rotation.random(200000, random_state=4).apply([0.0, 0.0, 1.0])  # uniform axes
    R_flip = 2 * n[:, :, None] * n[:, None, :] - np.eye(3)
    err = c - np.einsum("nij,j->ni", R_flip, c)  # (I - R_flip) c
    oracle = err.T @ err / len(err)
    np.testing.assert_allclose(flip_translation_covariance(1.0, c)[:3, :3], oracle, rtol=0.02, atol=0.02)
    np.testing.assert_allclose(flip_translation_covariance(0.25, c), 0.25 * flip_translation_covariance(1.0, c))
    np.testing.assert_array_equal(flip_translation_covariance(0.0, c), np.zeros((6, 6)))


def test_scale_pose_scales_translation_rows_and_columns():
    A = np.random.default_rng(5).normal(size=(6, 6))
    C = A @ A.T
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    T2, C2 = scale_pose(T, C, 0.25)
    np.testing.assert_allclose(T2[:3, 3], [0.25, 0.5, 0.75])
    x = np.random.default_rng(6).multivariate_normal(np.zeros(6), C, size=200000) * np.r_[np.full(3, 0.25), np.ones(3)]
    np.testing.assert_allclose(np.cov(x.T), C2, atol=0.03 * np.abs(C).max())
    np.testing.assert_array_equal(T[:3, 3], [1.0, 2.0, 3.0])  # inputs untouched


# ----------------------------------------------------------------------------- time


def test_stamp_gate_drops_older_frames_and_restarts_after_a_jump_back():
    g = StampGate(jump_threshold=1.0)
    for t in (10.0, 10.1):
        assert g.classify(t).action == "process"
        g.processed(t)
    assert g.classify(10.1).action == "process"  # a repeated stamp is not out of order
    d = g.classify(10.05)
    assert (d.action, round(d.back_s, 3)) == ("drop", 0.05)
    assert g.classify(10.2).action == "process"  # not processed yet (e.g. rejected): the gate does not move
    assert g.classify(10.15).action == "process"
    g.processed(10.2)
    d = g.classify(3.0)  # a bag played again
    assert d.action == "reset" and d.back_s == pytest.approx(7.2)
    g.processed(3.0)
    assert g.classify(3.1).action == "process" and g.classify(2.99).action == "drop"
    with pytest.raises(ValueError, match="jump_threshold must be > 0"):
        StampGate(0.0)


# ----------------------------------------------------------------------------- transport loss


@pytest.mark.parametrize("keep", [1.0, 0.9, 0.5, 0.25])
def test_stream_loss_from_stamps_of_a_lossy_30_hz_camera(keep):
    rng = np.random.default_rng(int(keep * 100))
    stamps = np.arange(150) / 30.0 + rng.normal(0.0, 0.002, 150)  # 5 s at 30 Hz, 2 ms stamp jitter
    arrived = rng.random(150) < keep
    arrived[[0, -1]] = True
    est = estimate_stream_loss(rng.permutation(stamps[arrived]))
    assert est.camera_rate_hz == pytest.approx(30.0, rel=0.02)
    assert est.received == arrived.sum()
    assert est.missing_share == pytest.approx(1 - arrived.mean(), abs=0.03)


def test_stream_loss_needs_a_regular_rate():
    rng = np.random.default_rng(6)
    irregular = estimate_stream_loss(np.cumsum(rng.uniform(0.01, 0.1, 100)))  # a triggered camera
    assert np.isnan(irregular.camera_rate_hz) and np.isnan(irregular.missing_share)
    assert np.isnan(estimate_stream_loss([0.0, 0.1, 0.2]).missing_share)  # too few frames
    assert estimate_stream_loss(np.repeat(np.arange(20) / 10.0, 2)).missing_share == 0.0  # repeats count once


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


def test_frame_stats_stream_loss_and_events():
    st = FrameStats(start=0.0, window=5.0)
    for i in range(150):  # every third frame of a 30 Hz camera is lost
        if i % 3 != 2:
            st.frame_received(i / 30, replaced=False, stamp=100 + i / 30)
    st.count("frames_low_confidence", 3)
    loss = st.stream_loss(now=5.0)
    assert loss.camera_rate_hz == pytest.approx(30.0) and loss.missing_share == pytest.approx(1 / 3, abs=0.01)
    assert st.summary(now=5.0)["frames_low_confidence"] == 3
    assert np.isnan(st.stream_loss(now=20.0).missing_share)  # window empty


def test_stream_loss_ignores_a_burst_among_long_gaps():
    # frames stamped microseconds apart in bursts, seconds between bursts: no camera rate
    t = np.concatenate([b + 1e-5 * np.arange(4) for b in (0.0, 1.3, 2.9, 4.2)])
    assert np.isnan(estimate_stream_loss(t).camera_rate_hz)


def test_node_status_most_serious_first():
    from kpn_ros.diagnostics import node_status
    from kpn_ros.stats import StreamLoss

    cfg = config.parse_config(config.default_values())
    summary = {"input_rate_hz": 20.0, "processing_rate_hz": 19.5, "rejected_in_window": 0}
    clean, lossy = StreamLoss(30.0, 60, 60, 0.0), StreamLoss(30.0, 40, 60, 1 / 3)
    no_rate = StreamLoss(float("nan"), 3, 3, float("nan"))

    def status(**kw):
        args = dict(summary=summary, loss=clean, errors_new=0, active=True, last_confidence=0.9,
                    min_confidence=0.5, cfg=cfg, window_s=5.0) | kw
        return node_status(**args)

    assert status() == ("ok", "19.5 Hz")
    level, text = status(loss=lossy)
    assert level == "warn" and "33% of the camera's frames never arrived" in text and "lose UDP fragments" in text
    assert status(loss=lossy, errors_new=2) == ("error", "2 frames failed to process")
    assert status(loss=no_rate)[0] == "ok"  # NaN share: no regular rate seen, no warning
    assert status(summary={**summary, "rejected_in_window": 4}) == ("warn", "4 messages rejected in the last 5 s")
    assert status(active=False) == ("ok", "inactive (lifecycle): not subscribed")
    assert status(last_confidence=0.2)[1].startswith("no confident object: confidence 0.20 < min_confidence 0.50")
    reliable = dataclasses.replace(cfg, image_qos_reliability="reliable")  # the default is best effort
    assert "raise image_qos.depth" in status(loss=lossy, cfg=reliable)[1]
