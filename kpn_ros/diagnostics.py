"""/diagnostics of the keypoint node: the DiagnosticArray message and the texts of its levels.

Pure functions; the node fills the values from kpn_ros.stats (docs/ros.md lists them).
"""
from __future__ import annotations

from collections.abc import Mapping

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from std_msgs.msg import Header

from .config import NodeConfig
from .stats import StreamLoss

DIAGNOSTIC_LEVELS = {
    "ok": DiagnosticStatus.OK,
    "warn": DiagnosticStatus.WARN,
    "error": DiagnosticStatus.ERROR,
    "stale": DiagnosticStatus.STALE,
}


def diagnostics_msg(
    name: str, hardware_id: str, level: str, message: str, values: Mapping[str, object], header: Header
) -> DiagnosticArray:
    """One DiagnosticStatus in a DiagnosticArray, as diagnostic_aggregator expects.

    Args:
        level: ``ok`` | ``warn`` | ``error`` | ``stale``.
        values: key -> value; floats are written with 4 significant digits.
    """
    if level not in DIAGNOSTIC_LEVELS:
        raise ValueError(f"diagnostic level must be one of {sorted(DIAGNOSTIC_LEVELS)}, got {level!r}")
    kv = [KeyValue(key=str(k), value=f"{v:.4g}" if isinstance(v, float) else str(v)) for k, v in values.items()]
    status = DiagnosticStatus(
        level=DIAGNOSTIC_LEVELS[level], name=name, message=message, hardware_id=hardware_id, values=kv
    )
    return DiagnosticArray(header=header, status=[status])


def diagnostic_values(msg: DiagnosticArray) -> dict[str, str]:
    """Key -> value of the first status of a DiagnosticArray (for clients and tests)."""
    if not msg.status:
        raise ValueError("DiagnosticArray has no status")
    return {kv.key: kv.value for kv in msg.status[0].values}


def loss_message(missing: float, camera_hz: float, received_hz: float, reliability: str) -> str:
    """The WARN text for frames lost before the node: what was measured, the cause, the fix."""
    head = (f"transport loss: {100 * missing:.0f}% of the camera's frames never arrived "
            f"(camera {camera_hz:.1f} Hz from stamps, {received_hz:.1f} Hz received)")
    if reliability == "best_effort":
        return (head + "; large best-effort frames lose UDP fragments: use image_qos.reliability:=reliable with a "
                "reliable publisher, transport:=compressed, shared memory, or larger socket buffers (docs/ros.md)")
    return (head + "; over reliable QoS this is the publisher or DDS history dropping frames: raise image_qos.depth "
            "and the publisher's depth, or check the camera driver (docs/ros.md)")


def node_status(
    summary: Mapping[str, float],
    loss: StreamLoss,
    errors_new: int,
    active: bool,
    last_confidence: float,
    min_confidence: float,
    cfg: NodeConfig,
    window_s: float,
) -> tuple[str, str]:
    """The node's diagnostic level and message, most serious first.

    error: frames failed to process since the last report; warn: transport loss at or
    over ``cfg.loss_warn_share``, or messages rejected in the window; ok otherwise, with
    what the node is doing (inactive, waiting, no confident object, its rate).

    Args:
        summary: :meth:`kpn_ros.stats.FrameStats.summary`.
        loss: :meth:`kpn_ros.stats.FrameStats.stream_loss`.
        errors_new: frames that failed since the last report.
    """
    if errors_new:
        return "error", f"{errors_new} frames failed to process"
    if loss.missing_share >= cfg.loss_warn_share:  # False for NaN (no regular rate seen)
        return "warn", loss_message(loss.missing_share, loss.camera_rate_hz, summary["input_rate_hz"],
                                    cfg.image_qos_reliability)
    if summary["rejected_in_window"]:
        return "warn", f"{summary['rejected_in_window']} messages rejected in the last {window_s:g} s"
    if not active:
        return "ok", "inactive (lifecycle): not subscribed"
    if summary["input_rate_hz"] == 0:
        return "ok", "waiting for images"
    if last_confidence < min_confidence:
        return "ok", (f"no confident object: confidence {last_confidence:.2f} < "
                      f"min_confidence {min_confidence:.2f}, no pose published")
    return "ok", f"{summary['processing_rate_hz']:.1f} Hz"
