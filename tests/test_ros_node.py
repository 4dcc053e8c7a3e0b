"""The keypoint node over real DDS, started the way ``ros2 run`` starts it.

kpn is pip-installed (a wheel of this source tree) into a temporary prefix; the
executable is found exactly as ros2run finds it (ament index lookup of the package
prefix, then the executable files under PREFIX/lib/kpn_ros) and started as a
subprocess. A test client in this process publishes images and checks the outputs.
DDS stays on this machine: a per-run ROS_DOMAIN_ID, localhost discovery, UDPv4.
"""

from __future__ import annotations

import array
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import tomllib
import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import numpy as np
import pytest
import rclpy
import torch
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import DescribeParameters, GetParameters, SetParameters
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import qos_profile_sensor_data
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_msgs.msg import Header
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker, MarkerArray

from kpn_core.car_photos import NO_CAR_PHOTOS, no_car_photo
from kpn_core.checkpoint import save_model
from kpn_core.config import ModelConfig
from kpn_core.model import KeypointNet
from kpn_ros import conversions as cv
from kpn_ros import diagnostics as dg
from kpn_ros.testing import make_test_image

ROOT = Path(__file__).resolve().parents[1]
NUM_KEYPOINTS = 6
DOMAIN_ID = 1 + os.getpid() % 100  # ports of domains above ~100 collide with FastDDS defaults
DDS_ENV = {
    "ROS_DOMAIN_ID": str(DOMAIN_ID),
    "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
    "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4",
}


# ----------------------------------------------------------------------------- install and lookup


def ros2run_executable(package: str, executable: str, ament_prefix_path: str) -> str:
    """What ``ros2 run PACKAGE EXECUTABLE`` would run (ros2pkg / ros2run logic).

    get_package_prefix through the ament index, then every executable file under
    PREFIX/lib/PACKAGE (hidden folders skipped) whose name is EXECUTABLE.
    """
    from ament_index_python.packages import get_package_prefix

    old = os.environ.get("AMENT_PREFIX_PATH")
    os.environ["AMENT_PREFIX_PATH"] = ament_prefix_path
    try:
        prefix = get_package_prefix(package)
    finally:
        if old is None:
            del os.environ["AMENT_PREFIX_PATH"]
        else:
            os.environ["AMENT_PREFIX_PATH"] = old
    found = []
    for dirpath, dirnames, filenames in os.walk(os.path.join(prefix, "lib", package)):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in sorted(filenames):
            path = os.path.join(dirpath, name)
            if os.access(path, os.X_OK) and name == executable:
                found.append(path)
    assert len(found) == 1, f"ros2 run {package} {executable}: found {found} under {prefix}"
    return found[0]


@pytest.fixture(scope="module")
def pip_prefix(tmp_path_factory) -> Path:
    """kpn built as a wheel from this tree and pip-installed (no deps) into a fresh prefix."""
    tmp = tmp_path_factory.mktemp("pip")
    src = tmp / "src"
    src.mkdir()
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    for f in ("pyproject.toml", pyproject["project"].get("readme", "README.md")):
        shutil.copy2(ROOT / f, src / f)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "build", "*.egg-info")
    for pattern in pyproject["tool"]["setuptools"]["packages"]["find"]["include"]:
        pkg = pattern.rstrip("*")
        shutil.copytree(ROOT / pkg, src / pkg, ignore=ignore)
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run(
        pip + ["wheel", "--no-deps", "--no-build-isolation", "-w", str(tmp / "wheel"), str(src)],
        check=True,
        capture_output=True,
        cwd=tmp,
    )
    wheel = next((tmp / "wheel").glob("kpn-*.whl"))
    prefix = tmp / "prefix"
    # --ignore-installed: never touch the kpn installed in this interpreter's environment.
    subprocess.run(
        pip + ["install", "--no-deps", "--ignore-installed", "--no-compile", "--prefix", str(prefix), str(wheel)],
        check=True,
        capture_output=True,
        cwd=tmp,
    )
    return prefix


def prefix_env(prefix: Path) -> dict[str, str]:
    """Environment of a process using the kpn installed in ``prefix``."""
    site = prefix / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
    env = {**os.environ, **DDS_ENV, "AMENT_PREFIX_PATH": str(prefix), "PYTHONPATH": str(site), "PYTHONUNBUFFERED": "1"}
    return env


def test_pip_install_places_the_executable_where_ros2_run_looks(pip_prefix):
    exe = ros2run_executable("kpn_ros", "keypoint_node", str(pip_prefix))
    assert Path(exe) == pip_prefix / "lib" / "kpn_ros" / "keypoint_node"
    package_xml = ET.parse(pip_prefix / "share" / "kpn_ros" / "package.xml").getroot()
    assert package_xml.get("format") == "3" and package_xml.findtext("name") == "kpn_ros"
    assert package_xml.find("export/build_type").text == "ament_python"
    deps = {e.text for e in package_xml.iter("exec_depend")}
    assert {
        "rclpy",
        "sensor_msgs",
        "geometry_msgs",
        "visualization_msgs",
        "diagnostic_msgs",
        "std_srvs",
        "std_msgs",
    } <= deps


@pytest.mark.parametrize("case", ["missing", "corrupt"])
def test_wrong_model_ends_the_node_with_one_error_line(pip_prefix, tmp_path, case):
    exe = ros2run_executable("kpn_ros", "keypoint_node", str(pip_prefix))
    model = tmp_path / "model.safetensors"
    if case == "corrupt":
        model.write_bytes(b"this is not a safetensors file")
    proc = subprocess.run(
        [exe, "--ros-args", "-p", f"model:={model}"],
        env=prefix_env(pip_prefix),
        capture_output=True,
        text=True,
        timeout=60,
    )
    lines = (proc.stdout + proc.stderr).strip().splitlines()
    assert proc.returncode == 2
    assert len(lines) == 1 and "[ERROR]" in lines[0] and str(model) in lines[0], lines


# ----------------------------------------------------------------------------- the node and a client


@pytest.fixture(scope="module")
def model_path(tmp_path_factory) -> Path:
    """A randomly initialised small model (outputs are untrained but real)."""
    torch.manual_seed(0)
    return save_model(
        tmp_path_factory.mktemp("model") / "small", KeypointNet(ModelConfig.small(num_keypoints=NUM_KEYPOINTS))
    )


class Client:
    """A test node in its own context, spinning in a thread; records every message per topic."""

    def __init__(self) -> None:
        self.context = Context()
        rclpy.init(context=self.context, domain_id=DOMAIN_ID)
        self.node = rclpy.create_node("kpn_test_client", context=self.context)
        self.received: dict[str, list] = {}
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self.executor.spin, daemon=True)
        self._thread.start()

    def listen(self, msg_type, topic: str, qos=10) -> list:
        self.received[topic] = []
        self.node.create_subscription(msg_type, topic, self.received[topic].append, qos)
        return self.received[topic]

    def wait_for(self, predicate, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout} s waiting for {what}")
            time.sleep(0.02)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


@pytest.fixture(scope="module")
def dds_env():
    saved = {k: os.environ.get(k) for k in DDS_ENV}
    os.environ.update(DDS_ENV)
    yield
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture(scope="module")
def client(dds_env):
    c = Client()
    yield c
    c.close()


def start_node(pip_prefix: Path, ros_args: list[str], log: Path) -> subprocess.Popen:
    """The node as ros2 run starts it; its output goes to ``log`` (a pipe nobody reads could fill)."""
    exe = ros2run_executable("kpn_ros", "keypoint_node", str(pip_prefix))
    with open(log, "w") as f:
        proc = subprocess.Popen(
            [exe, "--ros-args", *ros_args], env=prefix_env(pip_prefix), stdout=f, stderr=subprocess.STDOUT
        )
    proc.log_path = log
    return proc


def node_output(proc: subprocess.Popen) -> str:
    return proc.log_path.read_text()


def stop_node(proc: subprocess.Popen) -> tuple[int, str]:
    """SIGINT (Ctrl-C), as ros2 run / launch do; returns (exit code, output)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    return proc.returncode, node_output(proc)


@pytest.fixture(scope="module")
def nodes(pip_prefix, model_path, dds_env, tmp_path_factory):
    """Two nodes started at once: default names, and everything remapped."""
    logs = tmp_path_factory.mktemp("logs")
    # Reliable input here, so that every frame of a test arrives (best effort may lose a
    # fragmented image under load); the remapped node keeps the best-effort default.
    # min_confidence 0: the random model's confidence means nothing; these tests need every pose.
    default = start_node(
        pip_prefix,
        [
            "-p",
            f"model:={model_path}",
            "-p",
            "min_confidence:=0.0",
            "-p",
            "diagnostics_period:=0.5",
            "-p",
            "image_qos.reliability:=reliable",
            "-p",
            "workers:=2",
            "-p",
            "num_threads:=1",
        ],
        logs / "default.log",
    )
    params = model_path.parent / "params.yaml"  # a parameter file, as launch files pass them
    params.write_text(
        f"/**:\n  ros__parameters:\n    model: {model_path}\n    reference: first\n"
        "    min_confidence: 0.0\n    onet_mirror: true\n    workers: 1\n    image_qos:\n      depth: 2\n"
    )
    remapped = start_node(
        pip_prefix,
        [
            "-r",
            "__node:=kpn_remapped",
            "-r",
            "image:=/cam/image_raw",
            "-r",
            "keypoints:=/cam/kp",
            "-r",
            "relative_pose:=/cam/pose",
            "--params-file",
            str(params),
        ],
        logs / "remapped.log",
    )
    procs = {"default": default, "remapped": remapped}
    yield procs
    for p in procs.values():
        stop_node(p)


def header(i: int, frame: str = "camera_optical_frame") -> Header:
    """A header stamped now (wall clock) plus ``i`` microseconds: unique, and later than every
    frame sent before, so the node's stamp-order gate never drops a test's frame."""
    return stamp_header(time.time() + 1e-6 * i, frame)


def stamp_header(t: float, frame: str = "camera_optical_frame") -> Header:
    h = Header(frame_id=frame)
    h.stamp.sec, h.stamp.nanosec = int(t), int(round((t - int(t)) * 1e9)) % 1_000_000_000
    return h


def image(i: int, encoding: str = "rgb8", size=(96, 128), padding: int = 0) -> Image:
    rgb = np.random.default_rng(i).integers(0, 256, size=(*size, 3), dtype=np.uint8)
    return make_test_image(rgb, encoding, header(i), padding=padding)


def connect(client: Client, proc: subprocess.Popen, publisher, outputs: list[str], timeout: float = 45.0) -> None:
    """Wait until the node is up and each output topic carries a message for a frame we sent.

    Discovery is not symmetric in time: seeing the node's publisher does not mean the
    node has matched our subscription yet, so warm-up frames are sent until every
    output has arrived once.
    """

    def alive():
        if proc.poll() is not None:
            raise AssertionError(f"node exited with {proc.returncode}: {node_output(proc)}")
        return True

    def discovered():
        return (
            alive()
            and publisher.get_subscription_count() > 0
            and all(client.node.count_publishers(t) > 0 for t in outputs)
        )

    client.wait_for(discovered, timeout, f"the node's topics {outputs}")
    received = [client.received[t] for t in outputs]
    start = [len(r) for r in received]
    deadline = time.monotonic() + 15
    k = 0
    while not all(len(r) > n for r, n in zip(received, start, strict=True)):
        assert alive() and time.monotonic() < deadline, f"no warm-up output on {outputs}"
        publisher.publish(image(9000 + k))
        k += 1
        time.sleep(0.25)


def send_best_effort(client: Client, pub, msg, outputs: list, tries: int = 4) -> None:
    """Publish ``msg`` until an output carries its stamp (a best-effort link may lose it)."""
    key = cv.header_key(msg.header)
    for _ in range(tries):
        pub.publish(msg)
        try:
            client.wait_for(lambda: key in by_stamp(outputs), 3, "")
            return
        except AssertionError:
            continue
    raise AssertionError(f"no output for frame {key} after {tries} tries")


def send_camera_info(client: Client, info_pub, info: CameraInfo, node: str, timeout: float = 45.0) -> None:
    """Publish ``info`` until the node's /diagnostics say it uses CameraInfo intrinsics
    (the node only stores it: there is no output of its own to wait on)."""
    diags = client.listen(DiagnosticArray, "/diagnostics")

    def uses_it():
        return any(
            d.status[0].name.startswith(node + ":") and dg.diagnostic_values(d).get("intrinsics") == "camera_info"
            for d in list(diags)
        )

    deadline = time.monotonic() + timeout
    while not uses_it():
        assert time.monotonic() < deadline, f"{node} never took the CameraInfo"
        info_pub.publish(info)
        try:
            client.wait_for(uses_it, 2.0, "")
        except AssertionError:
            continue


def by_stamp(msgs) -> dict:
    return {cv.header_key(m.header): m for m in msgs}


def check_keypoints(msg: PointCloud2, width: int, height: int) -> np.ndarray:
    rec = cv.pointcloud2_to_structured(msg)
    assert len(rec) == NUM_KEYPOINTS and msg.is_dense
    assert list(rec["id"]) == list(range(NUM_KEYPOINTS))
    xyz = np.stack([rec["x"], rec["y"], rec["z"]], axis=1)
    assert np.isfinite(xyz).all() and (rec["z"] > 0).all()
    assert ((rec["u"] >= -0.5) & (rec["u"] <= width - 0.5) & (rec["v"] >= -0.5) & (rec["v"] <= height - 0.5)).all()
    return rec


def test_keypoints_pose_markers_and_debug_image_for_each_frame(client, nodes):
    pub = client.node.create_publisher(Image, "/image", 10)
    kps = client.listen(PointCloud2, "/keypoints")
    poses = client.listen(PoseWithCovarianceStamped, "/relative_pose")
    markers = client.listen(MarkerArray, "/markers")
    debug = client.listen(Image, "/debug_image")
    connect(client, nodes["default"], pub, ["/keypoints", "/relative_pose", "/markers", "/debug_image"])
    # One frame per encoding the node reads, some with row padding; spaced so none is dropped.
    sent = [image(1, "bgr8", padding=4), image(2, "rgb8"), image(3, "mono16", padding=2), image(4, "bgra8")]
    for msg in sent:
        pub.publish(msg)
        client.wait_for(
            lambda msg=msg: cv.header_key(msg.header) in by_stamp(kps), 10, f"keypoints of frame {msg.header.stamp}"
        )
    keys = {cv.header_key(m.header) for m in sent}
    client.wait_for(
        lambda: (
            keys <= set(by_stamp(poses))
            and keys <= set(by_stamp(debug))
            and keys <= {cv.header_key(a.markers[0].header) for a in markers}
        ),
        10,
        "every output of every frame",
    )
    kp, pose, dbg = by_stamp(kps), by_stamp(poses), by_stamp(debug)
    for msg in sent:
        key = cv.header_key(msg.header)
        check_keypoints(kp[key], msg.width, msg.height)
        p = pose[key].pose
        q = np.array([p.pose.orientation.x, p.pose.orientation.y, p.pose.orientation.z, p.pose.orientation.w])
        cov = np.asarray(p.covariance).reshape(6, 6)
        assert abs(np.linalg.norm(q) - 1) < 1e-9 and np.isfinite(cov).all() and np.allclose(cov, cov.T)
        assert (dbg[key].width, dbg[key].height, dbg[key].encoding) == (msg.width, msg.height, "rgb8")
    assert len(by_stamp(kps)) == len(kps)  # one output per frame
    first = markers[0].markers
    assert first[0].action == Marker.DELETEALL and sum(m.type == Marker.SPHERE for m in first) == NUM_KEYPOINTS


def test_a_burst_leaves_in_stamp_order_from_several_workers(client, nodes):
    # The start-up line of each node (it may not be written yet when this test runs first).
    for name, text in (("default", "2 worker(s) of 1 thread(s)"), ("remapped", "1 worker(s)")):
        # -p workers:=2 on 2 cores; workers: 1 in the remapped node's parameter file
        client.wait_for(lambda n=name, t=text: t in node_output(nodes[n]), 60, f"the {name} node's start-up line")
    pub = client.node.create_publisher(Image, "/image", 10)
    kps = client.listen(PointCloud2, "/keypoints")
    poses = client.listen(PoseWithCovarianceStamped, "/relative_pose")
    connect(client, nodes["default"], pub, ["/keypoints", "/relative_pose"])
    kps.clear()
    burst = [image(900 + i) for i in range(30)]  # back to back: the workers overlap, some frames are replaced
    sent = {cv.header_key(m.header) for m in burst}
    # In two halves, the second once some frame of the first is out: on a loaded machine the
    # transport may keep only the newest of 30 back-to-back frames, and one frame is trivially in order.
    for msg in burst[:15]:
        pub.publish(msg)
    client.wait_for(lambda: any(cv.header_key(m.header) in sent for m in kps), 20, "keypoints of the first half")
    for msg in burst[15:]:
        pub.publish(msg)
    last = cv.header_key(burst[-1].header)
    client.wait_for(lambda: last in by_stamp(kps), 20, "keypoints of the burst's last frame")
    got = [cv.header_key(m.header) for m in kps if cv.header_key(m.header) in sent]
    assert len(got) >= 2 and got == sorted(got) and len(set(got)) == len(got)  # in stamp order, each once
    client.wait_for(lambda: last in by_stamp(poses), 10, "relative_pose of the last frame")


def test_camera_info_gives_the_points_its_intrinsics(client, nodes):
    pub = client.node.create_publisher(Image, "/image", 10)
    info_pub = client.node.create_publisher(CameraInfo, "/camera_info", 10)
    kps = client.listen(PointCloud2, "/keypoints")
    connect(client, nodes["default"], pub, ["/keypoints"])
    client.wait_for(lambda: info_pub.get_subscription_count() > 0, 10, "camera_info subscription")
    K = np.array([[150.0, 0.0, 60.0], [0.0, 140.0, 50.0], [0.0, 0.0, 1.0]])
    info = CameraInfo(header=header(0), width=128, height=96)
    info.k = K.ravel()
    send_camera_info(client, info_pub, info, "/keypoint_node")
    msg = image(20)
    pub.publish(msg)
    client.wait_for(lambda: cv.header_key(msg.header) in by_stamp(kps), 10, "keypoints")
    rec = check_keypoints(by_stamp(kps)[cv.header_key(msg.header)], 128, 96)
    # Pinhole projection of the published 3D points with that K gives the published pixels.
    np.testing.assert_allclose(K[0, 0] * rec["x"] / rec["z"] + K[0, 2], rec["u"], atol=1e-3)
    np.testing.assert_allclose(K[1, 1] * rec["y"] / rec["z"] + K[1, 2], rec["v"], atol=1e-3)


def test_malformed_messages_are_dropped_and_the_next_good_frame_processed(client, nodes):
    pub = client.node.create_publisher(Image, "/image", 10)
    info_pub = client.node.create_publisher(CameraInfo, "/camera_info", 10)
    kps = client.listen(PointCloud2, "/keypoints")
    diags = client.listen(DiagnosticArray, "/diagnostics")
    connect(client, nodes["default"], pub, ["/keypoints", "/diagnostics"])
    bad = []
    for i, change in enumerate(
        [
            dict(encoding="yuv422"),
            dict(encoding="16UC1"),
            dict(step=10),
            dict(height=0),
            dict(width=0),
            dict(data=image(0).data[:-7]),
            dict(data=image(0).data[:0]),
            dict(height=8, width=8, step=24, data=image(0).data[:192]),
        ]
    ):  # below min_image_size
        msg = image(100 + i)
        for k, v in change.items():
            setattr(msg, k, v)
        bad.append(msg)
    for msg in bad:
        pub.publish(msg)
        time.sleep(0.03)
    info_pub.publish(CameraInfo(header=header(300), width=128, height=96))  # K all zero: uncalibrated
    time.sleep(0.2)
    good = image(400)
    pub.publish(good)
    client.wait_for(lambda: cv.header_key(good.header) in by_stamp(kps), 10, "keypoints of the good frame")
    check_keypoints(by_stamp(kps)[cv.header_key(good.header)], 128, 96)
    assert not any(cv.header_key(m.header) in by_stamp(kps) for m in bad)
    assert nodes["default"].poll() is None  # still alive

    # Diagnostics count the rejections (the newest-frame slot may have replaced some
    # bad frames before they were decoded: those count as dropped).
    def counted():
        if not diags:
            return False
        v = {k: int(x) for k, x in dg.diagnostic_values(diags[-1]).items() if k.startswith(("rejected_", "frames_"))}
        return v.get("rejected_camera_info", 0) >= 1 and v.get("rejected_image", 0) + v["frames_dropped"] >= len(bad)

    try:
        client.wait_for(counted, 5, "rejections in /diagnostics")
    finally:
        print(dg.diagnostic_values(diags[-1]) if diags else "no diagnostics")


def test_reset_reference_service(client, nodes):
    pub = client.node.create_publisher(Image, "/image", 10)
    poses = client.listen(PoseWithCovarianceStamped, "/relative_pose")
    connect(client, nodes["default"], pub, ["/relative_pose"])
    assert call(client, Trigger, "/keypoint_node/reset_reference", Trigger.Request()).success
    frames = [image(500), image(501)]
    for msg in frames:
        pub.publish(msg)
        client.wait_for(lambda msg=msg: cv.header_key(msg.header) in by_stamp(poses), 10, "relative_pose")
    p0, p1 = (by_stamp(poses)[cv.header_key(m.header)].pose for m in frames)
    # The frame after a reset is the reference: exactly the identity, with the floor
    # covariance (never zero); the next frame's covariance is larger.
    c0, c1 = np.asarray(p0.covariance).reshape(6, 6), np.asarray(p1.covariance).reshape(6, 6)
    assert p0.pose.orientation.w == 1.0 and np.all(np.linalg.eigvalsh(c0) > 0)
    assert np.all(np.diag(c1) >= np.diag(c0))


def call(client: Client, srv_type, name: str, request, timeout: float = 20.0, resend_after: float = 3.0):
    """The response to an idempotent ``request`` on service ``name``, sent again while unanswered.

    A response can be lost on a loaded machine: rmw_fastrtps gives the server 100 ms to match a
    new client's response reader, then drops the response (the node warns "failed to send
    response (timeout)"). Asking again every ``resend_after`` s is what a robust client does.
    """
    srv = client.node.create_client(srv_type, name)
    assert srv.wait_for_service(timeout_sec=timeout), name
    deadline = time.monotonic() + timeout
    futures = []
    while time.monotonic() < deadline:
        futures.append(srv.call_async(request))
        resend_at = min(deadline, time.monotonic() + resend_after)
        while time.monotonic() < resend_at:
            for future in futures:
                if future.done():
                    return future.result()
            time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout} s waiting for {name} response ({len(futures)} requests)")


def test_parameters_have_descriptors_and_are_validated_at_runtime(client, nodes):
    described = call(
        client,
        DescribeParameters,
        "/keypoint_node/describe_parameters",
        DescribeParameters.Request(names=["model", "reference", "image_qos.depth"]),
    ).descriptors
    assert "previous" in described[1].additional_constraints and described[0].description
    assert "takes effect at configure" in described[0].description and "configure" not in described[1].description

    def set_string(name, value):
        p = Parameter(name=name, value=ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value))
        return call(
            client, SetParameters, "/keypoint_node/set_parameters", SetParameters.Request(parameters=[p])
        ).results[0]

    bad = set_string("reference", "sideways")
    assert not bad.successful and "previous or first" in bad.reason
    refused = set_string("model", "/elsewhere.safetensors")  # configured: only dynamic parameters change
    assert not refused.successful and "deactivate and clean up first" in refused.reason
    assert set_string("reference", "previous").successful


def test_remapped_names_parameter_file_and_clean_shutdown_on_sigint(client, nodes):
    pub = client.node.create_publisher(Image, "/cam/image_raw", qos_profile_sensor_data)
    kps = client.listen(PointCloud2, "/cam/kp")
    poses = client.listen(PoseWithCovarianceStamped, "/cam/pose")
    proc = nodes["remapped"]
    connect(client, proc, pub, ["/cam/kp", "/cam/pose"])
    assert "/kpn_remapped/reset_reference" in dict(client.node.get_service_names_and_types())
    request = GetParameters.Request(names=["reference", "image_qos.depth", "model"])
    values = call(client, GetParameters, "/kpn_remapped/get_parameters", request).values
    assert (values[0].string_value, values[1].integer_value) == ("first", 2)  # from the parameter file
    frames = [image(600), image(601)]
    for msg in frames:
        send_best_effort(client, pub, msg, poses)
    assert {cv.header_key(m.header) for m in frames} <= set(by_stamp(kps))
    code, out = stop_node(proc)
    assert code == 0, out
    assert "Traceback" not in out


def test_stamps_out_of_order_are_dropped_and_a_jump_back_resets_the_reference(client, nodes):
    pub = client.node.create_publisher(Image, "/image", 10)
    kps = client.listen(PointCloud2, "/keypoints")
    poses = client.listen(PoseWithCovarianceStamped, "/relative_pose")
    diags = client.listen(DiagnosticArray, "/diagnostics")
    connect(client, nodes["default"], pub, ["/keypoints", "/relative_pose", "/diagnostics"])
    t0 = time.time() + 10.0
    rgb = [np.random.default_rng(800 + i).integers(0, 256, size=(96, 128, 3), dtype=np.uint8) for i in range(4)]
    first, second = (make_test_image(rgb[i], "rgb8", stamp_header(t0 + 0.1 * i)) for i in range(2))
    late = make_test_image(rgb[2], "rgb8", stamp_header(t0 + 0.05))  # older than `second`: out of order
    replay = make_test_image(rgb[3], "rgb8", stamp_header(t0 - 100.0))  # the clock restarted
    for msg in (first, second):
        pub.publish(msg)
        client.wait_for(lambda msg=msg: cv.header_key(msg.header) in by_stamp(poses), 10, "relative_pose")

    def counted(key):
        return lambda: bool(diags) and int(dg.diagnostic_values(diags[-1]).get(key, 0)) >= 1

    pub.publish(late)
    client.wait_for(counted("frames_out_of_order"), 20, "frames_out_of_order in /diagnostics")
    pub.publish(replay)
    client.wait_for(lambda: cv.header_key(replay.header) in by_stamp(poses), 10, "relative_pose after the jump")
    client.wait_for(counted("time_jumps"), 20, "time_jumps in /diagnostics")
    assert cv.header_key(late.header) not in by_stamp(kps)  # dropped: outputs never go back in time
    # After the jump the reference restarts: the replayed frame is its own reference (identity),
    # not a motion from `second`, 100 s in its future.
    p = by_stamp(poses)[cv.header_key(replay.header)].pose.pose
    assert (p.orientation.w, p.position.x, p.position.y, p.position.z) == (1.0, 0.0, 0.0, 0.0)
    assert "out of order" in node_output(nodes["default"]) and "jumped back" in node_output(nodes["default"])


def test_missing_frames_turn_diagnostics_warn_naming_transport_loss(client, nodes):
    """A 30 Hz camera stream of which every third frame never arrives (a lossy link, made
    deterministic by not sending those frames): the node estimates the camera's rate from
    the stamps and says what is lost, why and what to do."""
    pub = client.node.create_publisher(Image, "/image", 10)
    diags = client.listen(DiagnosticArray, "/diagnostics")
    connect(client, nodes["default"], pub, ["/diagnostics"])
    rgb = np.random.default_rng(900).integers(0, 256, size=(96, 128, 3), dtype=np.uint8)
    t0, start = time.time(), time.monotonic()

    def warned():
        return any(d.status[0].level == b"\x01" and "transport loss" in d.status[0].message for d in diags[-3:])

    i = 0
    while time.monotonic() - start < 6.0 or not warned():  # 6 s: the node's 5 s window holds only this stream
        assert time.monotonic() - start < 60, f"no transport-loss WARN; last: {diags[-1].status[0].message}"
        if i % 3 != 2:
            pub.publish(make_test_image(rgb, "rgb8", stamp_header(t0 + i / 30.0)))
        i += 1
        time.sleep(max(0.0, start + i / 30.0 - time.monotonic()))
    status = next(d.status[0] for d in reversed(diags) if "transport loss" in d.status[0].message)
    v = {kv.key: kv.value for kv in status.values}
    assert float(v["camera_rate_hz"]) == pytest.approx(30.0, rel=0.05)
    assert float(v["input_missing_share"]) == pytest.approx(1 / 3, abs=0.08)
    assert "reliable" in status.message and "docs/ros.md" in status.message
    # When the stream is whole again the warning goes away.
    t1, start, i = time.time() + 1.0, time.monotonic(), 0
    seen = len(diags)
    while not any("transport loss" not in d.status[0].message for d in diags[seen:]):
        assert time.monotonic() - start < 60, "the transport-loss WARN never cleared"
        pub.publish(make_test_image(rgb, "rgb8", stamp_header(t1 + i / 30.0)))
        i += 1
        time.sleep(max(0.0, start + i / 30.0 - time.monotonic()))


def test_compressed_transport_follows_the_remapped_image_topic_and_ignores_raw(
    client, pip_prefix, model_path, dds_env, tmp_path
):
    proc = start_node(
        pip_prefix,
        [
            "-r",
            "__node:=kpn_jpeg",
            "-r",
            "image:=/front/image_raw",
            "-r",
            "keypoints:=/front/kp",
            "-p",
            f"model:={model_path}",
            "-p",
            "transport:=compressed",
            "-p",
            "min_confidence:=0.0",
            "-p",
            "image_qos.reliability:=reliable",
        ],
        tmp_path / "jpeg.log",
    )
    try:
        raw = client.node.create_publisher(Image, "/front/image_raw", 10)
        jpeg = client.node.create_publisher(CompressedImage, "/front/image_raw/compressed", 10)
        kps = client.listen(PointCloud2, "/front/kp")
        client.wait_for(
            lambda: jpeg.get_subscription_count() > 0 or proc.poll() is not None,
            45,
            "a subscription on /front/image_raw/compressed",
        )
        assert proc.poll() is None, node_output(proc)
        assert raw.get_subscription_count() == 0  # one transport, never both
        assert client.node.count_subscribers("/image/compressed") == 0  # not the unremapped name
        rgb = np.random.default_rng(7).integers(0, 256, size=(96, 128, 3), dtype=np.uint8)
        msgs = []
        for i in range(3):
            c = CompressedImage(header=header(i), format="jpeg")
            c.data = array.array("B", cv2.imencode(".jpg", rgb)[1].tobytes())
            msgs.append(c)
        client.wait_for(lambda: client.node.count_publishers("/front/kp") > 0, 20, "keypoints publisher")
        for c in msgs:
            send_best_effort(client, jpeg, c, kps)
        c = CompressedImage(header=header(50), format="jpeg")  # bad data: dropped, the node goes on
        c.data = array.array("B", b"\xff\xd8\xff garbage")
        jpeg.publish(c)
        client.wait_for(lambda: "dropped compressed message" in node_output(proc), 20, "the bad JPEG warning")
        after = CompressedImage(header=header(60), format="jpeg")
        after.data = msgs[0].data
        send_best_effort(client, jpeg, after, kps)
        assert len(by_stamp(kps)) == len(kps)  # one output per frame: nothing processed twice
    finally:
        stop_node(proc)


def test_a_real_best_effort_640x480_stream_is_diagnosed_as_transport_loss(
    client, pip_prefix, model_path, dds_env, tmp_path
):
    """Raw 640x480 frames at 30 Hz over best effort (the node's default QoS, UDPv4): whatever
    share the link loses, /diagnostics estimates it from the stamps (compared with the rate that
    did arrive), and WARNs naming transport loss when it is above loss_warn_share."""
    import cv2
    from skimage import data

    proc = start_node(
        pip_prefix,
        [
            "-r",
            "__node:=kpn_lossy",
            "-r",
            "image:=/lossy/image",
            "-r",
            "keypoints:=/lossy/kp",
            "-p",
            f"model:={model_path}",
            "-p",
            "min_confidence:=0.0",
            "-p",
            "diagnostics_period:=0.5",
        ],
        tmp_path / "lossy.log",
    )
    try:
        pub = client.node.create_publisher(Image, "/lossy/image", qos_profile_sensor_data)
        client.listen(PointCloud2, "/lossy/kp")
        diags = client.listen(DiagnosticArray, "/diagnostics")
        connect(client, proc, pub, ["/lossy/kp"])
        frame = cv2.resize(data.astronaut(), (640, 480), interpolation=cv2.INTER_AREA)
        template = make_test_image(frame, "bgr8", header(0))
        start, t0, i = time.monotonic(), time.time(), 0
        while time.monotonic() - start < 8.0:  # more than the node's 5 s window
            template.header = stamp_header(t0 + i / 30.0)
            pub.publish(template)
            i += 1
            time.sleep(max(0.0, start + i / 30.0 - time.monotonic()))
        time.sleep(1.0)  # a diagnostics message that has counted every frame that arrived
        mine = [d.status[0] for d in diags if d.status[0].name.startswith("/kpn_lossy")]
        last = {kv.key: kv.value for kv in mine[-1].values}
        # the share of the i frames sent that reached the node, from its own count: the oracle for the
        # estimate from the stamps (counting arrivals per second instead misjudges a late message's window)
        arrived = int(last["frames_received"]) / i
        estimate = float(last["input_missing_share"])
        print(
            f"sent {i}, arrived {arrived:.2f}, estimated missing {estimate:.2f}, "
            f"camera {last['camera_rate_hz']} Hz: "
            f"{mine[-1].message}"
        )
        if arrived > 0.2:  # enough frames for an estimate (a regular rate is visible)
            assert float(last["camera_rate_hz"]) == pytest.approx(30.0, rel=0.1)
            assert estimate == pytest.approx(1.0 - arrived, abs=0.12)
        if estimate > 0.15:
            assert mine[-1].level == b"\x01" and "transport loss" in mine[-1].message
            assert "image_qos.reliability:=reliable" in mine[-1].message
    finally:
        stop_node(proc)


# ----------------------------------------------------------------------------- lifecycle and start-up


LIFECYCLE_TARGET = {
    "configure": "inactive",
    "activate": "active",
    "deactivate": "inactive",
    "cleanup": "unconfigured",
    "shutdown": "finalized",
}


def lifecycle(client: Client, node: str, transition: str | None = None, timeout: float = 60.0):
    """Drive ``node`` over the standard lifecycle services: the state label after ``transition``.

    A change_state answer can be lost like any other (see :func:`call`), but the request is not
    idempotent; so when it goes unanswered the node's state says whether the transition was
    made. If not, the same request is sent again: it was lost, or it failed (the state is
    unchanged) and sending it again fails again with an answer.
    """
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState

    def state() -> str:
        return call(client, GetState, f"{node}/get_state", GetState.Request(), timeout=timeout).current_state.label

    if transition is None:
        return state()
    srv = client.node.create_client(ChangeState, f"{node}/change_state")
    assert srv.wait_for_service(timeout_sec=timeout), node
    request = ChangeState.Request(transition=Transition(label=transition))
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        future = srv.call_async(request)
        answer_by = min(deadline, time.monotonic() + 5.0)
        while not future.done() and time.monotonic() < answer_by:
            time.sleep(0.02)
        if future.done():
            return state() if future.result().success else "failed: " + state()
        now = state()  # answered after the node finished the transition
        if now == LIFECYCLE_TARGET[transition]:
            return now
    raise AssertionError(f"timed out after {timeout} s waiting for {node} to {transition}")


def test_lifecycle_transitions_over_the_standard_services(client, pip_prefix, model_path, dds_env, tmp_path):
    missing = tmp_path / "not-yet.safetensors"
    proc = start_node(
        pip_prefix,
        [
            "-r",
            "__node:=kpn_managed",
            "-r",
            "image:=/managed/image",
            "-r",
            "keypoints:=/managed/kp",
            "-p",
            "autostart:=false",
            "-p",
            f"model:={missing}",
            "-p",
            "min_confidence:=0.0",
            "-p",
            "image_qos.reliability:=reliable",
        ],
        tmp_path / "managed.log",
    )
    node = "/kpn_managed"
    try:
        pub = client.node.create_publisher(Image, "/managed/image", 10)
        kps = client.listen(PointCloud2, "/managed/kp")
        assert lifecycle(client, node) == "unconfigured"
        assert pub.get_subscription_count() == 0 and client.node.count_publishers("/managed/kp") == 0
        # configure fails on a bad model and the node stays unconfigured; fixed, it succeeds
        assert lifecycle(client, node, "configure") == "failed: unconfigured"
        assert f"parameter model: {missing}: no such file" in node_output(proc)
        p = Parameter(
            name="model", value=ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=str(model_path))
        )
        assert (
            call(client, SetParameters, f"{node}/set_parameters", SetParameters.Request(parameters=[p]))
            .results[0]
            .successful
        )  # unconfigured: allowed
        assert lifecycle(client, node, "configure") == "inactive"
        client.wait_for(lambda: client.node.count_publishers("/managed/kp") > 0, 20, "keypoints publisher")
        assert pub.get_subscription_count() == 0  # inactive: not subscribed, so nothing is processed
        assert lifecycle(client, node, "activate") == "active"
        connect(client, proc, pub, ["/managed/kp"])
        assert lifecycle(client, node, "deactivate") == "inactive"
        client.wait_for(lambda: pub.get_subscription_count() == 0, 20, "the image subscription to go")
        n = len(kps)
        pub.publish(image(1))
        assert lifecycle(client, node, "cleanup") == "unconfigured"  # frees the model, destroys publishers
        client.wait_for(lambda: client.node.count_publishers("/managed/kp") == 0, 20, "publishers to go")
        assert len(kps) == n  # nothing was processed while inactive
        assert lifecycle(client, node, "configure") == "inactive"
        assert lifecycle(client, node, "activate") == "active"
        connect(client, proc, pub, ["/managed/kp"])
        assert lifecycle(client, node, "shutdown") == "finalized"
        assert proc.poll() is None  # finalized, still answering until it is stopped
    finally:
        code, out = stop_node(proc)
    assert code == 0 and "Traceback" not in out, out


@pytest.mark.parametrize(
    "args, expected",
    [
        (["-p", "min_confidance:=0.5"], "unknown parameter 'min_confidance'; did you mean min_confidence?"),
        (["-p", "model:="], "parameter model: empty value in '-p model:='"),
        (["-p", "use_compressed:=true"], "use_compressed no longer exists; use transport"),
        (["-p", "transport:=theora"], "parameter transport: expected one of raw, compressed, got 'theora'"),
        (["--params-file", "{yaml_typo}"], "unknown parameter 'refrence'; did you mean reference?"),
        (["--params-file", "{yaml_empty}"], "parameter device has no value (line 4)"),
    ],
)
def test_bad_parameters_end_the_node_with_one_error_line(pip_prefix, tmp_path, args, expected):
    (tmp_path / "typo.yaml").write_text("keypoint_node:\n  ros__parameters:\n    refrence: first\n")
    (tmp_path / "empty.yaml").write_text("/**:\n  ros__parameters:\n    reference: first\n    device:\n")
    args = [a.format(yaml_typo=tmp_path / "typo.yaml", yaml_empty=tmp_path / "empty.yaml") for a in args]
    exe = ros2run_executable("kpn_ros", "keypoint_node", str(pip_prefix))
    proc = subprocess.run(
        [exe, "--ros-args", *args], env=prefix_env(pip_prefix), capture_output=True, text=True, timeout=90
    )
    lines = (proc.stdout + proc.stderr).strip().splitlines()
    assert proc.returncode == 2, lines
    assert len(lines) == 1 and "[ERROR]" in lines[0] and expected in lines[0], lines


def test_shipped_parameter_file_and_rviz_config_are_installed_where_ros_users_look(pip_prefix):
    import yaml

    from kpn_ros import config

    share = pip_prefix / "share" / "kpn_ros" / "config"
    assert (share / "keypoint_node.yaml").read_text() == config.params_yaml()
    rviz = yaml.safe_load((share / "keypoint_node.rviz").read_text())
    topics = {d["Topic"]["Value"]: d["Class"] for d in rviz["Visualization Manager"]["Displays"]}
    assert topics == {
        "/debug_image": "rviz_default_plugins/Image",
        "/markers": "rviz_default_plugins/MarkerArray",
        "/keypoints": "rviz_default_plugins/PointCloud2",
        "/object_pose": "rviz_default_plugins/PoseWithCovariance",
        "/relative_pose": "rviz_default_plugins/PoseWithCovariance",
    }


def test_ros2_run_with_the_shipped_parameter_file_starts_an_active_node(
    client, pip_prefix, model_path, dds_env, tmp_path
):
    params = pip_prefix / "share" / "kpn_ros" / "config" / "keypoint_node.yaml"
    proc = start_node(
        pip_prefix,
        [
            "--params-file",
            str(params),
            "-r",
            "__node:=kpn_shipped",
            "-r",
            "image:=/shipped/image",
            "-r",
            "keypoints:=/shipped/kp",
            "-p",
            f"model:={model_path}",
        ],
        tmp_path / "shipped.log",
    )
    try:
        pub = client.node.create_publisher(Image, "/shipped/image", qos_profile_sensor_data)
        client.listen(PointCloud2, "/shipped/kp")
        connect(client, proc, pub, ["/shipped/kp"])
        assert lifecycle(client, "/kpn_shipped") == "active"  # autostart: ros2 run gives an active node
    finally:
        stop_node(proc)


# ----------------------------------------------------------------------------- a trained model


def orbit_camera(azimuth_deg: float, elevation_deg: float, distance: float) -> np.ndarray:
    """cam_from_world of a camera on a sphere around the object, looking at its centre, up = +z."""
    from kpn_core.geometry import look_at

    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    eye = distance * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return look_at(
        torch.tensor(eye), torch.zeros(3, dtype=torch.float64), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    ).numpy()


def test_relative_pose_of_a_known_motion_with_the_shipped_model(client, pip_prefix, dds_env, tmp_path):
    """Two renders of a held-out procedural object, 40 degrees apart in azimuth: the node's
    relative_pose (default model, no model parameter) must recover the motion."""
    from kpn_core.checkpoint import read_header
    from kpn_core.config import DEFAULT_CAMERA_DISTANCE, DEFAULT_FOV_DEG
    from kpn_core.geometry import intrinsics_from_fov, relative_pose, rotation_distance
    from kpn_core.instances import procedural_instance
    from kpn_core.renderer import render_views
    from kpn_ros.config import SHIPPED_MODEL

    assert SHIPPED_MODEL.is_file(), f"kpn_core ships no trained model at {SHIPPED_MODEL}: this check needs one"
    cfg, info = read_header(SHIPPED_MODEL)
    category = info.get("category", "car")
    size = cfg.image_size
    K = intrinsics_from_fov(DEFAULT_FOV_DEG, size, size).numpy()
    cams = np.stack([orbit_camera(az, 25.0, DEFAULT_CAMERA_DISTANCE) for az in (20.0, 60.0)])
    rgb = render_views(procedural_instance(category, seed=987654, index=0), cams, K, size)[0]  # (2, S, S, 3)
    T_true = relative_pose(torch.from_numpy(cams[0]), torch.from_numpy(cams[1])).numpy()  # points_b = T points_a

    proc = start_node(
        pip_prefix,
        [
            "-r",
            "__node:=kpn_trained",
            "-r",
            "image:=/trained/image",
            "-r",
            "camera_info:=/trained/camera_info",
            "-r",
            "relative_pose:=/trained/pose",
            "-r",
            "keypoints:=/trained/kp",
        ],
        tmp_path / "trained.log",
    )
    try:
        pub = client.node.create_publisher(Image, "/trained/image", 10)
        info_pub = client.node.create_publisher(CameraInfo, "/trained/camera_info", 10)
        poses = client.listen(PoseWithCovarianceStamped, "/trained/pose")
        client.listen(PointCloud2, "/trained/kp")
        connect(client, proc, pub, ["/trained/kp"])  # warm-up noise frames get keypoints, not poses
        ci = CameraInfo(header=header(0), width=size, height=size)
        ci.k = K.ravel()
        send_camera_info(client, info_pub, ci, "/kpn_trained")
        frames = [make_test_image(rgb[i], "rgb8", header(700 + i)) for i in range(2)]
        for msg in frames:
            send_best_effort(client, pub, msg, poses)
        p = by_stamp(poses)[cv.header_key(frames[1].header)].pose.pose
        from scipy.spatial.transform import Rotation

        R = Rotation.from_quat([p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]).as_matrix()
        err = np.degrees(rotation_distance(torch.from_numpy(R), torch.from_numpy(T_true[:3, :3])).item())
        motion = np.degrees(
            rotation_distance(torch.eye(3, dtype=torch.float64), torch.from_numpy(T_true[:3, :3])).item()
        )
        assert err < 15.0, f"relative_pose rotation is {err:.1f} deg off a {motion:.1f} deg motion"
    finally:
        stop_node(proc)


# ----------------------------------------------------------------------------- trust: confidence gates the poses


@pytest.fixture(scope="module")
def calibrated_model(tmp_path_factory) -> Path:
    """The shipped model with a confidence calibration and keypoint template.

    The shipped file itself when it carries them; else the shipped network calibrated here
    with kpn_core.calibrate (held-out renders of 8 procedural cars on black, the model's
    training domain, seed 31337, and kpn_core's builtin photographs as negatives), exactly as
    ``kpn calibrate`` does.
    """
    import sys

    from kpn_core.calibrate import calibrate_model
    from kpn_core.checkpoint import load_model
    from kpn_core.confidence import INFO_KEY
    from kpn_core.object_pose import TEMPLATE_KEY
    from kpn_core.photos import background_files
    from kpn_ros.config import SHIPPED_MODEL

    model, info = load_model(SHIPPED_MODEL)
    if INFO_KEY in info and TEMPLATE_KEY in info:
        return SHIPPED_MODEL
    sys.path.insert(0, str(Path(__file__).parent))
    from helpers import render_tiny

    tmp = tmp_path_factory.mktemp("calibration")
    data = render_tiny(
        tmp / "cars", models=8, pairs_per_model=4, size=model.cfg.image_size, seed=31337, backgrounds="none"
    )
    result = calibrate_model(
        model, info, data, background_files("builtin"), crops_per_photo=24, max_views=512, retemplate=False, seed=0
    )
    return save_model(tmp / "shipped_calibrated", model, result.info)


def test_confidence_gates_the_poses_of_photos_and_held_out_cars_at_the_models_threshold(
    client, pip_prefix, calibrated_model, dds_env, tmp_path
):
    """min_confidence left at its default, the model's own threshold. Every frame gets keypoints
    carrying its confidence; exactly the frames at or above the threshold get object_pose and
    relative_pose, the others are counted in /diagnostics and clear the markers. Held-out
    photographs without a car stay below it (at most 1 of 13 may not: the model's part), held-out
    procedural cars on black mostly above; their object_pose is the Detector's own, in the camera
    frame, in metres with object_size."""
    from kpn_core.config import DEFAULT_CAMERA_DISTANCE, DEFAULT_FOV_DEG
    from kpn_core.geometry import intrinsics_from_fov
    from kpn_core.instances import procedural_instance
    from kpn_core.predict import Detector
    from kpn_core.renderer import render_views

    detector = Detector.from_checkpoint(calibrated_model)
    threshold, size = detector.confidence_threshold, detector.size
    K = intrinsics_from_fov(DEFAULT_FOV_DEG, size, size).numpy()
    cams = np.stack(
        [orbit_camera(az, 20.0, DEFAULT_CAMERA_DISTANCE) for az in (15.0, 75.0, 135.0, 195.0, 255.0, 315.0)]
    )
    cars = np.concatenate(
        [render_views(procedural_instance("car", seed=424242, index=i), cams, K, size)[0] for i in range(2)]
    )  # (12, S, S, 3): instances neither trained nor calibrated on
    ns = "/trust"
    proc = start_node(
        pip_prefix,
        [
            "-r",
            "__node:=kpn_trust",
            "-r",
            f"image:={ns}/image",
            "-r",
            f"camera_info:={ns}/camera_info",
            "-r",
            f"keypoints:={ns}/kp",
            "-r",
            f"relative_pose:={ns}/rel",
            "-r",
            f"object_pose:={ns}/obj",
            "-r",
            f"markers:={ns}/markers",
            "-p",
            f"model:={calibrated_model}",
            "-p",
            "object_size:=4.0",
            "-p",
            "image_qos.reliability:=reliable",
            "-p",
            "diagnostics_period:=0.5",
        ],
        tmp_path / "trust.log",
    )
    try:
        pub = client.node.create_publisher(Image, f"{ns}/image", 10)
        info_pub = client.node.create_publisher(CameraInfo, f"{ns}/camera_info", 10)
        kps = client.listen(PointCloud2, f"{ns}/kp")
        rel = client.listen(PoseWithCovarianceStamped, f"{ns}/rel")
        obj = client.listen(PoseWithCovarianceStamped, f"{ns}/obj")
        markers = client.listen(MarkerArray, f"{ns}/markers")
        connect(client, proc, pub, [f"{ns}/kp"])
        # Photos first, without CameraInfo (their sizes differ); then the cars with their K.
        photos = [make_test_image(no_car_photo(n), "rgb8", header(i)) for i, n in enumerate(NO_CAR_PHOTOS)]
        for msg in photos:  # one at a time: each frame is processed
            pub.publish(msg)
            client.wait_for(lambda msg=msg: cv.header_key(msg.header) in by_stamp(kps), 30, "keypoints of a photo")
        info = CameraInfo(header=header(0), width=size, height=size)
        info.k = K.ravel()
        send_camera_info(client, info_pub, info, "/kpn_trust")
        car_msgs = [make_test_image(c, "rgb8", header(100 + i)) for i, c in enumerate(cars)]
        for msg in car_msgs:
            pub.publish(msg)
            client.wait_for(lambda msg=msg: cv.header_key(msg.header) in by_stamp(kps), 30, "keypoints of a car")

        def marker_of():
            return {cv.header_key(a.markers[0].header): a for a in list(markers)}

        client.wait_for(
            lambda: set(map(cv.header_key, (m.header for m in photos + car_msgs))) <= set(marker_of()),
            30,
            "markers of every frame",
        )
        conf = {cv.header_key(k.header): float(cv.pointcloud2_to_structured(k)["confidence"][0]) for k in list(kps)}
        photo_keys = [cv.header_key(m.header) for m in photos]
        car_keys = [cv.header_key(m.header) for m in car_msgs]
        client.wait_for(
            lambda: len(set(car_keys) & set(by_stamp(obj))) >= sum(conf[k] >= threshold for k in car_keys),
            30,
            "object poses of the confident cars",
        )
        report = (
            f"threshold {threshold:.3f}; photos "
            f"{dict(zip(NO_CAR_PHOTOS, [round(conf[k], 3) for k in photo_keys], strict=True))}; cars "
            f"{[round(conf[k], 3) for k in car_keys]}"
        )
        print(report)
        # The node's part, exactly: a frame gets both poses if and only if its published
        # confidence reaches the threshold; a low-confidence frame clears the display.
        for k in photo_keys + car_keys:
            above = conf[k] >= threshold
            assert (k in by_stamp(obj), k in by_stamp(rel)) == (above, above), (k, conf[k], report)
        for k in photo_keys:
            if conf[k] < threshold:
                assert {m.ns for m in marker_of()[k].markers} <= {"kpn", "kpn/confidence"}, k
        # The model's part (issue 9's calibration), with the thresholds stated: at most 1 of the
        # 13 held-out photographs (8%) and at least 75% of the held-out cars over the threshold.
        false_poses = [n for n, k in zip(NO_CAR_PHOTOS, photo_keys, strict=True) if conf[k] >= threshold]
        assert len(false_poses) <= 1, f"photographs without a car that got a pose: {false_poses}; " + report
        confident = [k for k in car_keys if conf[k] >= threshold]
        assert len(confident) >= 0.75 * len(car_keys), report
        for msg, rgb in zip(car_msgs, cars, strict=True):
            k = cv.header_key(msg.header)
            if k not in confident:
                continue
            mine = detector(rgb, K=K)  # the node's object pose is the Detector's, in metres (x 4.0 / 2)
            p = by_stamp(obj)[k].pose
            R = Rotation.from_quat(
                [p.pose.orientation.x, p.pose.orientation.y, p.pose.orientation.z, p.pose.orientation.w]
            ).as_matrix()
            np.testing.assert_allclose(R, mine.object_pose[:3, :3], atol=1e-4)
            np.testing.assert_allclose(
                [p.pose.position.x, p.pose.position.y, p.pose.position.z],
                2.0 * mine.object_pose[:3, 3],
                rtol=1e-4,
                atol=1e-5,
            )
            C = np.asarray(p.covariance).reshape(6, 6)
            assert np.all(np.linalg.eigvalsh(0.5 * (C + C.T)) > 0)  # never zero
            np.testing.assert_allclose(C[3:, 3:], mine.object_pose_cov[3:, 3:], rtol=1e-4)  # rotation block unscaled
            np.testing.assert_allclose(C[:3, :3], 4.0 * mine.object_pose_cov[:3, :3], rtol=1e-4)  # metres^2
            axes = [m for m in marker_of()[k].markers if m.ns == "kpn/object"]
            assert [m.type for m in axes] == [Marker.ARROW] * 3
            a, b = (np.array([q.x, q.y, q.z]) for q in axes[0].points)
            np.testing.assert_allclose(b - a, 2.0 * R[:, 0], atol=1e-4)  # x axis, half the object's 4 m long side
        diags = client.listen(DiagnosticArray, "/diagnostics")
        client.wait_for(
            lambda: any(
                d.status[0].name.startswith("/kpn_trust:")
                and int(dg.diagnostic_values(d).get("frames_low_confidence", 0)) >= len(photo_keys)
                for d in list(diags)
            ),
            30,
            "frames_low_confidence in /diagnostics",
        )
    finally:
        stop_node(proc)
