"""ROS 2 managed node: KeypointNet keypoints, confidence, object and relative pose, RViz markers.

    ros2 run kpn_ros keypoint_node --ros-args -r image:=/camera/image_rect \\
        -r camera_info:=/camera/camera_info -p model:=runs/cars/model

Lifecycle (rclpy LifecycleNode, the standard ``~/change_state`` / ``~/get_state``
services): parameters are declared at construction (an unknown one ends the node);
*configure* validates them, loads and warms the model and creates the publishers;
*activate* subscribes and starts the worker; *deactivate* unsubscribes and stops it;
*cleanup* frees the model. With ``autostart`` (default) the node configures and
activates itself, so ``ros2 run`` gives a working node as before.

Threads: the executor thread runs the subscription callbacks, which only store the
newest frame (:class:`kpn_ros.pipeline.LatestSlot`) and count, the diagnostics timer,
the services and the lifecycle transitions. One worker thread decodes the newest
frame (kpn_ros.conversions), runs the model (kpn_core.predict.Detector) and publishes.

Topics, parameters, frames and what confidence gates: docs/ros.md.

Why ~500 lines in one module: it is one class, whose lifecycle transitions, callbacks
and worker share the node's state, and its entry point. What can be pure is elsewhere:
parameters (config), slot / stamp gate / reference (pipeline), counters (stats),
messages (conversions, markers, diagnostics).
"""
from __future__ import annotations

import os

# Before torch is imported: with GNU OpenMP's default (spinning) wait policy two
# threads on a busy 2-core robot computer are several times slower than one
# (docs/performance.md). A user's own setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import dataclasses
import gc
import re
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
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_msgs.msg import Header
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from kpn_core.predict import Detector, Prediction

from . import conversions as conv
from . import diagnostics, markers
from .config import PARAMETERS, NodeConfig, check_known, parse_config, parse_crop, ros_args_error, worker_plan
from .pipeline import InOrder, LatestSlot, ReferenceTracker, StampGate, pose_gate, scale_pose
from .stats import FrameStats

NODE_NAME = "keypoint_node"
WARN_PERIOD_S = 2.0  # at most one warning per kind of bad input per period

_RELIABILITY = {"best_effort": ReliabilityPolicy.BEST_EFFORT, "reliable": ReliabilityPolicy.RELIABLE}
_DYNAMIC = {p.name for p in PARAMETERS if p.dynamic}


def qos_profile(reliability: str, depth: int) -> QoSProfile:
    """Keep-last, volatile QoS (sensor-data style with ``best_effort``)."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=_RELIABILITY[reliability],
        durability=DurabilityPolicy.VOLATILE,
    )


class KeypointNode(LifecycleNode):
    """The keypoint node (a managed node; see the module docstring for the transitions).

    Raises (at construction):
        ValueError: a parameter override the node does not declare (the message names
            the closest declared one).
        ParameterException: an override of the wrong type.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        for p in PARAMETERS:
            constraints = f"one of: {', '.join(p.choices)}" if p.choices else ""
            when = "" if p.dynamic else " (takes effect at configure)"
            self.declare_parameter(
                p.name, p.default,
                ParameterDescriptor(description=p.description + when, additional_constraints=constraints),
            )
        # Parameters given on the command line or in a --params-file for this node
        # (rclpy keeps them in _parameter_overrides): a misspelt one must not pass silently.
        check_known(getattr(self, "_parameter_overrides", {}).keys(), extra=self._parameters.keys())
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.cfg: NodeConfig | None = None
        self.detector: Detector | None = None
        self.configure_error: str | None = None
        self.min_confidence = float("nan")
        self._active = False
        self._inputs: list = []
        self._outputs: list = []
        self._slot: LatestSlot[tuple[str, Any, float]] = LatestSlot()
        self._in_order = InOrder()
        self._num_workers = 1
        self._workers: list[threading.Thread] = []
        self._notice_lock = threading.Lock()  # the throttled warnings and notices of every worker
        self._info_lock = threading.Lock()
        self._camera_info: tuple[np.ndarray, tuple[int, int]] | None = None
        self._said: set[str] = set()  # one-time notices already given
        self._last_warning: dict[str, tuple[float, int]] = {}  # kind -> (time, suppressed since)
        self._errors_reported = 0
        self._last_confidence = float("nan")
        self.stats = FrameStats(start=time.monotonic())
        self.tracker = ReferenceTracker()  # replaced at configure, with the validated parameters
        self.gate = StampGate()

    # ------------------------------------------------------------------ lifecycle transitions

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Validate the parameters, load and warm up the model, create publishers and services."""
        try:
            cfg = parse_config({p.name: self.get_parameter(p.name).value for p in PARAMETERS})
            if cfg.device.startswith("cuda"):
                index = int(cfg.device.partition(":")[2] or 0)
                if not torch.cuda.is_available() or index >= torch.cuda.device_count():
                    n = torch.cuda.device_count()
                    raise ValueError(f"parameter device: {cfg.device} requested but torch sees {n} CUDA devices")
            threads = worker_plan(cfg.workers, cfg.num_threads, cfg.device, len(os.sched_getaffinity(0)))
            if threads:
                torch.set_num_threads(threads)
            detector = Detector.from_checkpoint(
                cfg.model, device=cfg.device, precision=cfg.precision, onet_mirror=cfg.onet_mirror
            )
            if detector.num_keypoints < 3:
                raise ValueError(
                    f"parameter model: {cfg.model} predicts {detector.num_keypoints} keypoints; relative_pose needs 3"
                )
            detector(np.zeros((detector.size, detector.size, 3), np.uint8))  # warm-up: the first frame is not slower
        except (ValueError, OSError, RuntimeError, KeyError) as e:
            self.configure_error = str(e).splitlines()[0] if str(e) else type(e).__name__
            self.get_logger().error(self.configure_error)
            return TransitionCallbackReturn.FAILURE
        self.configure_error = None
        self.cfg, self.detector, self._num_workers = cfg, detector, cfg.workers
        self.min_confidence = self._resolve_min_confidence(cfg.min_confidence)
        self.tracker = ReferenceTracker(cfg.reference)
        self.gate = StampGate(cfg.time_jump_threshold)
        self.stats = FrameStats(start=time.monotonic())
        self._said.clear()

        qout = qos_profile(cfg.output_qos_reliability, cfg.output_qos_depth)
        pub = dict(qos_profile=qout, qos_overriding_options=QoSOverridingOptions.with_default_policies())
        self.pub_keypoints = self.create_publisher(PointCloud2, "keypoints", **pub)
        self.pub_pose = self.create_publisher(PoseWithCovarianceStamped, "relative_pose", **pub)
        self.pub_object_pose = self.create_publisher(PoseWithCovarianceStamped, "object_pose", **pub)
        self.pub_markers = self.create_publisher(MarkerArray, "markers", **pub)
        self.pub_debug = self.create_publisher(Image, "debug_image", **pub)
        self.pub_diagnostics = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._outputs = [self.pub_keypoints, self.pub_pose, self.pub_object_pose, self.pub_markers,
                             self.pub_debug, self.pub_diagnostics]
        self._reset_service = self.create_service(Trigger, "~/reset_reference", self._on_reset_reference)
        self._diagnostics_timer = self.create_timer(cfg.diagnostics_period, self._publish_diagnostics)
        self.get_logger().info(
            f"configured: model {cfg.model} ({detector.num_keypoints} keypoints, {detector.size}x{detector.size}, "
            f"{cfg.device}, {cfg.precision}), {cfg.workers} worker(s) of {torch.get_num_threads()} thread(s), "
            f"min_confidence {self.min_confidence:.3g}"
        )
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Subscribe to the image (one transport) and the camera info; start the workers."""
        cfg = self.cfg
        qin = qos_profile(cfg.image_qos_reliability, cfg.image_qos_depth)
        # The standard ROS 2 mechanism on top: -p qos_overrides./TOPIC.subscription.reliability:=...
        sub = dict(qos_profile=qin, qos_overriding_options=QoSOverridingOptions.with_default_policies())
        image_topic = self.resolve_topic_name("image")  # with remapping and namespace applied
        if cfg.transport == "compressed":
            # image_transport's convention: <base topic>/compressed, from the RESOLVED base topic.
            topic = image_topic.rstrip("/") + "/compressed"
            self._inputs = [self.create_subscription(
                CompressedImage, topic, lambda m: self._enqueue("compressed", m), **sub)]
        else:
            topic = image_topic
            self._inputs = [self.create_subscription(Image, "image", lambda m: self._enqueue("image", m), **sub)]
        self._inputs.append(self.create_subscription(CameraInfo, "camera_info", self._on_camera_info, **sub))
        self._slot, self._in_order = LatestSlot(self._num_workers), InOrder()  # a frame may wait per worker
        self._workers = [
            threading.Thread(target=self._work, args=(self._slot, self._in_order), name=f"kpn_inference_{i}",
                             daemon=True)
            for i in range(self._num_workers)
        ]
        self._active = True
        for worker in self._workers:
            worker.start()
        self.get_logger().info(f"active: listening on {topic} ({cfg.transport})")
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Unsubscribe and stop the workers (each finishes the frame it is on)."""
        self._stop_processing()
        self.get_logger().info("inactive: not subscribed")
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Destroy publishers, the service and the timer; free the model."""
        self._release()
        self.get_logger().info("unconfigured: model freed")
        return super().on_cleanup(state)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_processing()
        self._release()
        return super().on_shutdown(state)

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_processing()
        self._release()
        return TransitionCallbackReturn.SUCCESS  # back to unconfigured

    def _stop_processing(self) -> None:
        self._active = False
        for s in self._inputs:
            self.destroy_subscription(s)
        self._inputs = []
        self._join_workers()

    def _join_workers(self) -> None:
        self._slot.close()
        for worker in self._workers:
            if worker is not threading.current_thread():
                worker.join(timeout=10.0)
        self._workers = []

    def _release(self) -> None:
        if self.cfg is None:
            return
        self.destroy_timer(self._diagnostics_timer)
        self.destroy_service(self._reset_service)
        for p in self._outputs:
            self.destroy_publisher(p)
        self._outputs = []
        self.cfg, self.detector = None, None
        with self._info_lock:
            self._camera_info = None
        gc.collect()
        if torch.cuda.is_available():
            torch.cuda.empty_cache()

    def _resolve_min_confidence(self, value: float) -> float:
        """The ``min_confidence`` parameter, negative meaning the model's own threshold."""
        if value >= 0:
            return float(value)
        return float(self.detector.confidence_threshold)

    def _on_set_parameters(self, params: list) -> SetParametersResult:
        """Dynamic parameters change any time; the others only while unconfigured."""
        for p in params:
            if p.name not in _DYNAMIC and self.cfg is not None and p.name in {q.name for q in PARAMETERS}:
                return SetParametersResult(
                    successful=False, reason=f"{p.name} takes effect at configure: deactivate and clean up first")
            if p.name == "reference" and p.value not in ("previous", "first"):
                reason = f"reference must be previous or first, got {p.value!r}"
                return SetParametersResult(successful=False, reason=reason)
            if p.name == "marker_diameter" and not p.value >= 0:
                return SetParametersResult(successful=False, reason=f"marker_diameter must be >= 0, got {p.value}")
            if p.name == "min_confidence" and not p.value <= 1:
                return SetParametersResult(successful=False, reason=f"min_confidence must be <= 1, got {p.value}")
            if p.name == "min_flag_score" and not 0 <= p.value <= 1:
                return SetParametersResult(successful=False, reason=f"min_flag_score must be in [0, 1], got {p.value}")
        if self.cfg is None:
            return SetParametersResult(successful=True)
        for p in params:
            if p.name == "reference":
                self.tracker.mode = p.value
                self.tracker.reset()
            elif p.name == "min_confidence":
                self.min_confidence = self._resolve_min_confidence(p.value)
            if p.name in _DYNAMIC:
                self.cfg = dataclasses.replace(self.cfg, **{p.name: p.value})
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------ callbacks (executor thread)

    def _enqueue(self, kind: str, msg: Any) -> None:
        now = time.monotonic()
        self.stats.frame_received(now, self._slot.put((kind, msg, now)), stamp=conv.stamp_seconds(msg.header))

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
        response.message = "the next confident frame becomes the reference"
        return response

    def _publish_diagnostics(self) -> None:
        if self.cfg is None:
            return
        now = time.monotonic()
        s = self.stats.summary(now)
        loss = self.stats.stream_loss(now)
        errors_new = s["errors"] - self._errors_reported
        self._errors_reported = s["errors"]
        level, text = diagnostics.node_status(
            s, loss, errors_new, self._active, self._last_confidence, self.min_confidence, self.cfg, self.stats.window
        )
        with self._info_lock:
            intrinsics = "camera_info" if self._camera_info is not None else "model_default"
        values = {**s, "camera_rate_hz": loss.camera_rate_hz, "input_missing_share": loss.missing_share,
                  "confidence_last": self._last_confidence, "min_confidence": self.min_confidence,
                  "state": "active" if self._active else "inactive", "transport": self.cfg.transport,
                  "intrinsics": intrinsics, "model": str(self.cfg.model), "device": self.cfg.device}
        header = Header(stamp=self.get_clock().now().to_msg())
        self.pub_diagnostics.publish(
            diagnostics.diagnostics_msg(
                f"{self.get_fully_qualified_name()}: keypoints", self.cfg.device, level, text, values, header
            )
        )

    # ------------------------------------------------------------------ worker thread

    def _work(self, slot: LatestSlot, in_order: InOrder) -> None:
        """One worker: take the newest frame, compute it (alongside the other workers),
        then publish it in its turn, so that outputs leave in the order frames were taken."""
        while not slot.closed:
            taken = slot.take_numbered(timeout=0.5)
            if taken is None:
                continue
            number, (kind, msg, t_arrival) = taken
            result = self._guarded(self._infer, kind, msg)
            with in_order.turn(number):  # entered also for a rejected frame: the next ones wait for it
                if result is not None:
                    self._guarded(self._emit, msg.header, *result, t_arrival)

    def _guarded(self, step, *args):
        """``step(*args)``; a bug must not silently end the stream: count, report, go on (None)."""
        try:
            return step(*args)
        except Exception:  # noqa: BLE001
            if self._slot.closed or not self.context.ok():
                return None  # deactivating or shutting down
            self.stats.error()
            self.get_logger().error(f"processing a frame failed:\n{traceback.format_exc()}", throttle_duration_sec=10.0)
            return None

    def _decode(self, kind: str, msg: Any) -> np.ndarray | None:
        """RGB of an Image / CompressedImage message, or None (counted) if it is bad."""
        try:
            rgb = conv.image_to_rgb(msg) if kind == "image" else conv.compressed_image_to_rgb(msg)
        except ValueError as e:
            self._reject(kind, e)
            return None
        h, w = rgb.shape[:2]
        if min(h, w) < self.cfg.min_image_size:
            self._reject(kind, ValueError(f"{w}x{h} image is smaller than min_image_size {self.cfg.min_image_size}"))
            return None
        return rgb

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

    def _check_time(self, stamp: float) -> bool:
        """Apply the stamp gate: False for an out-of-order frame (counted, warned)."""
        decision = self.gate.classify(stamp)
        if decision.action == "drop":
            self.stats.count("frames_out_of_order")
            self._warn_throttled("out_of_order", f"dropped a frame stamped {decision.back_s:.3f} s before the last "
                                 "processed one (out of order)")
            return False
        if decision.action == "reset":
            self.stats.count("time_jumps")
            self.tracker.reset()
            self._warn_throttled("time_jump", f"stamps jumped back {decision.back_s:.3f} s (clock restarted?): "
                                 "reference reset")
        return True

    def _infer(self, kind: str, msg: Any) -> tuple[np.ndarray, Prediction] | None:
        """The frame's RGB and prediction, or None when it is bad input (counted). Runs in parallel."""
        rgb = self._decode(kind, msg)
        if rgb is None:
            return None
        height, width = rgb.shape[:2]
        K = self._intrinsics_for(width, height)
        try:
            return rgb, self.detector(rgb, K=K, crop=parse_crop(self.cfg.crop, height, width))
        except ValueError as e:  # e.g. CameraInfo K the detector rejects
            self._reject(kind, e)
            return None

    def _emit(self, header: Header, rgb: np.ndarray, pred: Prediction, t_arrival: float) -> None:
        """Publish a computed frame unless it is out of order. Runs in frame order, one at a time."""
        stamp = conv.stamp_seconds(header)
        if not self._check_time(stamp):
            return
        self._publish(header, rgb, pred)
        self.gate.processed(stamp)
        now = time.monotonic()
        latency = self.get_clock().now().nanoseconds * 1e-9 - stamp
        self.stats.frame_processed(now, latency, now - t_arrival)

    def _publish(self, header: Header, rgb: np.ndarray, pred: Prediction) -> None:
        """All outputs of one frame, each with the input image's header.

        keypoints always (with the confidence in every point); relative_pose and
        object_pose only when the frame is confident; markers always (a DELETEALL,
        then keypoints and axes when confident, and the confidence as text).
        """
        cfg = self.cfg
        scale = cfg.object_size / 2.0 if cfg.object_size > 0 else 1.0  # model units (longest side 2) -> metres
        out = pred.scaled(scale) if scale != 1.0 else pred  # points, object pose and its covariance
        confidence = float(pred.confidence)
        held_back = pose_gate(confidence, float(pred.flag_score), self.min_confidence, cfg.min_flag_score)
        self._last_confidence = confidence
        self.pub_keypoints.publish(conv.keypoints_to_pointcloud2(out.points_cam, out.uv, header, confidence))
        object_T = None
        if held_back:
            self.stats.count(held_back)
        else:
            try:
                T, cov = self.tracker.update(pred)  # object units
            except ValueError as e:
                self._reject("pose", e)
            else:
                self.pub_pose.publish(conv.pose_to_msg(*scale_pose(T, cov, scale), header))
            if out.object_pose is not None:  # (tx, ty, tz, rx, ry, rz) covariance, flip-inflated, floored
                object_T = out.object_pose
                self.pub_object_pose.publish(conv.pose_to_msg(object_T, out.object_pose_cov, header))
        if cfg.publish_markers:
            self.pub_markers.publish(
                markers.frame_markers(out.points_cam, header, confidence, self.min_confidence, object_T,
                                      axes_length=scale, diameter=cfg.marker_diameter)
            )
        if self.pub_debug.get_subscription_count() > 0:  # the overlay costs a copy and drawing: only on demand
            overlay = markers.debug_overlay(rgb, out.uv, confidence, self.min_confidence)
            self.pub_debug.publish(conv.rgb_to_image(overlay, header))

    # ------------------------------------------------------------------ bad input, notices

    def _reject(self, kind: str, error: Exception) -> None:
        """Count a dropped message and warn, at most once per WARN_PERIOD_S per kind."""
        self.stats.message_rejected(time.monotonic(), kind)
        self._warn_throttled(kind, f"dropped {kind} message: {error}")

    def _warn_throttled(self, kind: str, text: str) -> None:
        now = time.monotonic()
        with self._notice_lock:
            last, suppressed = self._last_warning.get(kind, (-np.inf, 0))
            if now - last < WARN_PERIOD_S:
                self._last_warning[kind] = (last, suppressed + 1)
                return
            self._last_warning[kind] = (now, 0)
        more = f" ({suppressed} more since the last warning)" if suppressed else ""
        self.get_logger().warning(text + more)

    def _notice_once(self, key: str, text: str) -> None:
        with self._notice_lock:
            if key in self._said:
                return
            self._said.add(key)
        self.get_logger().info(text)

    # ------------------------------------------------------------------ shutdown

    def close(self) -> None:
        """Stop the workers (each finishing its current frame) and destroy the node."""
        self._active = False
        self._join_workers()
        self.destroy_node()


def _error_line(text: str) -> None:
    """One error line in ROS's console format, for failures before a node exists."""
    print(f"[ERROR] [{NODE_NAME}]: {text}", file=sys.stderr, flush=True)


def _rcl_error(e: Exception) -> str:
    """rcl's init error without its C source locations: 'Couldn't parse ...: No value at line 3'."""
    text = re.sub(r", at /\S+:\d+", "", str(e).splitlines()[0] if str(e) else type(e).__name__)
    return text.replace("failed to initialize rcl: ", "")


def main(argv: list[str] | None = None) -> int:
    """Console script ``keypoint_node`` (also ``ros2 run kpn_ros keypoint_node``).

    Returns:
        0 after a clean shutdown (SIGINT / SIGTERM), 2 when the arguments, the
        parameters or the model file are wrong (one error line says which).
    """
    args = sys.argv if argv is None else argv
    bad = ros_args_error(args)  # what rcl would refuse with a multi-line trace
    if bad:
        _error_line(bad)
        return 2
    try:
        rclpy.init(args=args)
    except Exception as e:  # noqa: BLE001  rclpy raises its C RCLError for unparsable arguments and files
        _error_line(_rcl_error(e))
        return 2
    node = None
    try:
        try:
            node = KeypointNode()
        except (ValueError, ParameterException) as e:
            _error_line(str(e).splitlines()[0])
            return 2
        if node.get_parameter("autostart").value:
            if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                return 2  # configure logged the one error line
            node.trigger_activate()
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
