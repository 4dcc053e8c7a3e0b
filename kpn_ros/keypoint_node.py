"""ROS 2 node: KeypointNet keypoints, relative pose and RViz markers for a camera stream.

    ros2 run kpn_ros keypoint_node --ros-args -r image:=/camera/image_rect \\
        -r camera_info:=/camera/camera_info -p model:=runs/cars/model

Threads: the executor thread runs the subscription callbacks, which only store the
newest frame (:class:`kpn_ros.pipeline.LatestSlot`) and count, and the diagnostics
timer and the reset service. One worker thread decodes the newest frame
(kpn_ros.conversions), runs the model (kpn_core.predict.Detector) and publishes.
Decoding, inference and message building are separate functions; a message that
cannot be decoded is counted, warned about (throttled) and dropped.

Topics, parameters and frames: docs/ros.md.
"""
from __future__ import annotations

import os

# Before torch is imported: with GNU OpenMP's default (spinning) wait policy two
# threads on a busy 2-core robot computer are several times slower than one
# (docs/performance.md). A user's own setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import dataclasses
import sys
import threading
import time
import traceback
from typing import Any

import numpy as np
import rclpy
import torch
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_msgs.msg import Header
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from kpn_core.predict import Detector, Prediction
from kpn_core.viz import draw_points

from . import conversions as conv
from .config import PARAMETERS, NodeConfig, parse_config, parse_crop
from .pipeline import LatestSlot, ReferenceTracker
from .stats import FrameStats

NODE_NAME = "keypoint_node"
WARN_PERIOD_S = 2.0  # at most one warning per kind of bad input per period

_RELIABILITY = {"best_effort": ReliabilityPolicy.BEST_EFFORT, "reliable": ReliabilityPolicy.RELIABLE}


def qos_profile(reliability: str, depth: int) -> QoSProfile:
    """Keep-last, volatile QoS (sensor-data style with ``best_effort``)."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=_RELIABILITY[reliability],
        durability=DurabilityPolicy.VOLATILE,
    )


def stamp_seconds(header: Header) -> float:
    return header.stamp.sec + 1e-9 * header.stamp.nanosec


class KeypointNode(Node):
    """The keypoint node. Construct, then :meth:`configure` (which may raise
    ``ValueError`` / ``ParameterException`` for bad parameters or a bad model file)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self.cfg: NodeConfig | None = None
        self.detector: Detector | None = None
        self._slot: LatestSlot[tuple[str, Any, float]] = LatestSlot()
        self._worker: threading.Thread | None = None
        self._info_lock = threading.Lock()
        self._camera_info: tuple[np.ndarray, tuple[int, int]] | None = None
        self._said: set[str] = set()  # one-time notices already given
        self._last_warning: dict[str, tuple[float, int]] = {}  # kind -> (time, suppressed since)
        self._errors_reported = 0
        self.stats = FrameStats(start=time.monotonic())

    # ------------------------------------------------------------------ start-up

    def configure(self) -> None:
        """Declare and validate parameters, load the model, create topics, start the worker."""
        for p in PARAMETERS:
            self.declare_parameter(
                p.name,
                p.default,
                ParameterDescriptor(
                    description=p.description,
                    read_only=not p.dynamic,
                    additional_constraints=f"one of: {', '.join(p.choices)}" if p.choices else "",
                ),
            )
        cfg = parse_config({p.name: self.get_parameter(p.name).value for p in PARAMETERS})
        if cfg.device.startswith("cuda"):
            index = int(cfg.device.partition(":")[2] or 0)
            if not torch.cuda.is_available() or index >= torch.cuda.device_count():
                n = torch.cuda.device_count()
                raise ValueError(f"parameter device: {cfg.device} requested but torch sees {n} CUDA devices")
        if cfg.num_threads:
            torch.set_num_threads(cfg.num_threads)
        detector = Detector.from_checkpoint(cfg.model, device=cfg.device, precision=cfg.precision)
        if detector.num_keypoints < 3:
            raise ValueError(
                f"parameter model: {cfg.model} predicts {detector.num_keypoints} keypoints; relative_pose needs 3"
            )
        detector(np.zeros((detector.size, detector.size, 3), np.uint8))  # warm-up: the first frame is not slower
        self.cfg, self.detector = cfg, detector
        self.tracker = ReferenceTracker(cfg.reference)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        qin = qos_profile(cfg.image_reliability, cfg.image_depth)
        qout = qos_profile(cfg.output_reliability, cfg.output_depth)
        # The standard ROS 2 mechanism on top: -p qos_overrides./TOPIC.subscription.reliability:=...
        overrides = QoSOverridingOptions.with_default_policies()
        sub = dict(qos_profile=qin, qos_overriding_options=overrides)
        self.create_subscription(Image, "image", lambda m: self._enqueue("image", m), **sub)
        if cfg.use_compressed:
            self.create_subscription(
                CompressedImage, "image/compressed", lambda m: self._enqueue("compressed", m), **sub
            )
        self.create_subscription(CameraInfo, "camera_info", self._on_camera_info, **sub)
        pub = dict(qos_profile=qout, qos_overriding_options=overrides)
        self.pub_keypoints = self.create_publisher(PointCloud2, "keypoints", **pub)
        self.pub_pose = self.create_publisher(PoseWithCovarianceStamped, "relative_pose", **pub)
        self.pub_markers = self.create_publisher(MarkerArray, "markers", **pub)
        self.pub_debug = self.create_publisher(Image, "debug_image", **pub)
        self.pub_diagnostics = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_service(Trigger, "~/reset_reference", self._on_reset_reference)
        self.create_timer(cfg.diagnostics_period, self._publish_diagnostics)

        self._worker = threading.Thread(target=self._work, name="kpn_inference", daemon=True)
        self._worker.start()
        self.get_logger().info(
            f"model {cfg.model} ({detector.num_keypoints} keypoints, {detector.size}x{detector.size}, "
            f"{cfg.device}, {cfg.precision}); listening on {self.resolve_topic_name('image')}"
            + (f" and {self.resolve_topic_name('image/compressed')}" if cfg.use_compressed else "")
        )

    def _on_set_parameters(self, params: list) -> SetParametersResult:
        """Runtime changes of the dynamic parameters (the others are read-only)."""
        for p in params:
            if p.name == "reference" and p.value not in ("previous", "first"):
                reason = f"reference must be previous or first, got {p.value!r}"
                return SetParametersResult(successful=False, reason=reason)
            if p.name == "marker_diameter" and not p.value >= 0:
                return SetParametersResult(successful=False, reason=f"marker_diameter must be >= 0, got {p.value}")
        for p in params:
            if p.name == "reference":
                self.tracker.mode = p.value
                self.tracker.reset()
            elif p.name in ("publish_markers", "marker_diameter"):
                self.cfg = dataclasses.replace(self.cfg, **{p.name: p.value})
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------ callbacks (executor thread)

    def _enqueue(self, kind: str, msg: Any) -> None:
        now = time.monotonic()
        self.stats.frame_received(now, self._slot.put((kind, msg, now)))

    def _on_camera_info(self, msg: CameraInfo) -> None:
        try:
            K = conv.camera_info_to_K(msg, self.cfg.camera_info_matrix)
        except ValueError as e:
            self._reject("camera_info", e)
            return
        with self._info_lock:
            self._camera_info = (K, conv.camera_info_size(msg))

    def _on_reset_reference(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self.tracker.reset()
        response.success = True
        response.message = "the next frame becomes the reference"
        return response

    def _publish_diagnostics(self) -> None:
        s = self.stats.summary(time.monotonic())
        errors_new = s["errors"] - self._errors_reported
        self._errors_reported = s["errors"]
        if errors_new:
            level, text = "error", f"{errors_new} frames failed to process"
        elif s["rejected_in_window"]:
            level, text = "warn", f"{s['rejected_in_window']} messages rejected in the last {self.stats.window:g} s"
        elif s["input_rate_hz"] == 0:
            level, text = "ok", "waiting for images"
        else:
            level, text = "ok", f"{s['processing_rate_hz']:.1f} Hz"
        with self._info_lock:
            intrinsics = "camera_info" if self._camera_info is not None else "model_default"
        values = {**s, "intrinsics": intrinsics, "model": str(self.cfg.model), "device": self.cfg.device}
        header = Header(stamp=self.get_clock().now().to_msg())
        self.pub_diagnostics.publish(
            conv.diagnostics_msg(
                f"{self.get_fully_qualified_name()}: keypoints", self.cfg.device, level, text, values, header
            )
        )

    # ------------------------------------------------------------------ worker thread

    def _work(self) -> None:
        while not self._slot.closed:
            item = self._slot.take(timeout=0.5)
            if item is None:
                continue
            try:
                self._process(*item)
            except Exception:  # noqa: BLE001  a bug must not silently end the stream: count, report, go on
                if self._slot.closed or not self.context.ok():
                    return  # shutting down: publishers are gone
                self.stats.error()
                self.get_logger().error(
                    f"processing a frame failed:\n{traceback.format_exc()}", throttle_duration_sec=10.0
                )

    def _decode(self, kind: str, msg: Any) -> np.ndarray | None:
        """RGB of an Image / CompressedImage message, or None (counted) if it is bad."""
        try:
            return conv.image_to_rgb(msg) if kind == "image" else conv.compressed_image_to_rgb(msg)
        except ValueError as e:
            self._reject(kind, e)
            return None

    def _intrinsics_for(self, width: int, height: int) -> np.ndarray | None:
        """K for a frame of this size from the latest CameraInfo, or None (model intrinsics)."""
        with self._info_lock:
            info = self._camera_info
        if info is None:
            self._notice_once(
                "no_info",
                f"no CameraInfo on {self.resolve_topic_name('camera_info')}: using the model's own intrinsics "
                "(3D points assume its training camera)",
            )
            return None
        K, size = info
        if size != (0, 0) and size != (width, height):
            problem = f"CameraInfo is for {size[0]}x{size[1]} images, this image is {width}x{height}"
            self._reject("camera_info", ValueError(problem))
            return None
        self._notice_once("info", f"using intrinsics from {self.resolve_topic_name('camera_info')}")
        return K

    def _process(self, kind: str, msg: Any, t_arrival: float) -> None:
        rgb = self._decode(kind, msg)
        if rgb is None:
            return
        height, width = rgb.shape[:2]
        K = self._intrinsics_for(width, height)
        try:
            pred = self.detector(rgb, K=K, crop=parse_crop(self.cfg.crop, height, width))
        except ValueError as e:  # e.g. CameraInfo K the detector rejects
            self._reject(kind, e)
            return
        if self.cfg.object_size > 0:  # model units (longest side 2) -> metres
            pred = pred.scaled(self.cfg.object_size / 2.0)
        self._publish(msg.header, rgb, pred)
        now = time.monotonic()
        latency = self.get_clock().now().nanoseconds * 1e-9 - stamp_seconds(msg.header)
        self.stats.frame_processed(now, latency, now - t_arrival)

    def _publish(self, header: Header, rgb: np.ndarray, pred: Prediction) -> None:
        """All outputs of one frame, each with the input image's header."""
        self.pub_keypoints.publish(conv.keypoints_to_pointcloud2(pred.points_cam, pred.uv, header))
        try:
            T, cov = self.tracker.update(pred)
        except ValueError as e:
            self._reject("pose", e)
        else:
            self.pub_pose.publish(conv.pose_to_msg(T, cov, header))
        cfg = self.cfg
        if cfg.publish_markers:
            markers = conv.keypoints_to_markers(pred.points_cam, header, diameter=cfg.marker_diameter or None)
            self.pub_markers.publish(markers)
        if self.pub_debug.get_subscription_count() > 0:  # the overlay costs a copy and drawing: only on demand
            self.pub_debug.publish(conv.rgb_to_image(draw_points(rgb, pred.uv, labels=True), header))

    # ------------------------------------------------------------------ bad input, notices

    def _reject(self, kind: str, error: Exception) -> None:
        """Count a dropped message and warn, at most once per WARN_PERIOD_S per kind."""
        now = time.monotonic()
        self.stats.message_rejected(now, kind)
        last, suppressed = self._last_warning.get(kind, (-np.inf, 0))
        if now - last < WARN_PERIOD_S:
            self._last_warning[kind] = (last, suppressed + 1)
            return
        more = f" ({suppressed} more since the last warning)" if suppressed else ""
        self.get_logger().warning(f"dropped {kind} message: {error}{more}")
        self._last_warning[kind] = (now, 0)

    def _notice_once(self, key: str, text: str) -> None:
        if key not in self._said:
            self._said.add(key)
            self.get_logger().info(text)

    # ------------------------------------------------------------------ shutdown

    def close(self) -> None:
        """Stop the worker (finishing its current frame) and destroy the node."""
        self._slot.close()
        if self._worker is not None:
            self._worker.join(timeout=10.0)
        self.destroy_node()


def main(argv: list[str] | None = None) -> int:
    """Console script ``keypoint_node`` (also ``ros2 run kpn_ros keypoint_node``).

    Returns:
        0 after a clean shutdown (SIGINT / SIGTERM), 2 when the parameters or the
        model file are wrong (one error line says which).
    """
    rclpy.init(args=sys.argv if argv is None else argv)
    node = None
    try:
        node = KeypointNode()
        try:
            node.configure()
        except (ValueError, ParameterException, FileNotFoundError) as e:
            node.get_logger().error(str(e).splitlines()[0] if str(e) else type(e).__name__)
            return 2
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.close()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
