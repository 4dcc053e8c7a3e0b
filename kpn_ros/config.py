"""The node's parameters: names, defaults, descriptions and validation, in one place.

:data:`PARAMETERS` is what the node declares (each with a ParameterDescriptor built
from it); :func:`parse_config` turns the values it gets back into a
:class:`NodeConfig` or raises ``ValueError`` naming the parameter and the value.
Nothing here needs a running ROS graph, so it is tested on its own.
"""
from __future__ import annotations

import difflib
import json
import re
import sys
import textwrap
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from kpn_core import fast
from kpn_core.checkpoint import SHIPPED_MODEL  # the default of ``model`` when it exists

#: Inference paths of kpn_core.fast; ``auto`` picks the fastest one for the device.
PRECISIONS: tuple[str, ...] = tuple(getattr(fast, "PRECISIONS", ("fp32",)))
DEFAULT_PRECISION = "auto" if "auto" in PRECISIONS else "fp32"

REFERENCE_MODES = ("previous", "first")
RELIABILITIES = ("best_effort", "reliable")
TRANSPORTS = ("raw", "compressed")
_DEVICE_RE = re.compile(r"^(cpu|cuda|cuda:\d+)$")
_BOX_RE = re.compile(r"^\s*(-?\d+)\s*,\s*(-?\d+)\s*,\s*(\d+)\s*,\s*(\d+)\s*$")
#: Parameters that used to exist: the error says what replaced them.
RENAMED = {"use_compressed": "transport (raw | compressed): -p transport:=compressed"}


@dataclass(frozen=True)
class Param:
    """One declared parameter: default (its type is the parameter's type), help text,
    whether it may change while the node is configured, and its NodeConfig field."""

    name: str
    default: Any
    description: str
    dynamic: bool = False
    choices: tuple[str, ...] | None = None

    @property
    def field(self) -> str:
        """The :class:`NodeConfig` attribute: the name with dots as underscores."""
        return self.name.replace(".", "_")


# The one place defaults live: NodeConfig, the shipped YAML (config/keypoint_node.yaml,
# checked by a test) and docs/ros.md all follow this table.
PARAMETERS: tuple[Param, ...] = (
    Param("model", "", "model file (.safetensors) or run directory; empty: the model shipped with kpn_core"),
    Param("device", "cpu", "torch device: cpu, cuda or cuda:N"),
    Param("precision", DEFAULT_PRECISION, "inference path of kpn_core.fast: " + ", ".join(PRECISIONS),
          choices=PRECISIONS),
    Param("onet_mirror", False, "orientation flag from the O-Net's points averaged with the mirrored crop's: "
          "fewer flips from a noisy O-Net, twice its cost (not with precision onnx; docs/usage.md)"),
    Param("num_threads", 0, "torch CPU threads; 0: torch's default with one worker, the cores shared out "
          "between several"),
    Param("workers", 2, "frames processed at once, each on its own thread, outputs in input order "
          "(2: the shipped 64 px model gives 29-30 Hz of 30 on 2 cores, one worker 20-28; docs/ros.md)"),
    Param("crop", "center", "object region given to the network: center (largest centred square), "
          "full (whole frame, resized without keeping the aspect ratio) or x0,y0,w,h in input pixels"),
    Param("reference", "previous", "relative_pose is from this frame to the current one: previous | first "
          "(first: the first confident frame after start or ~/reset_reference)", dynamic=True,
          choices=REFERENCE_MODES),
    Param("transport", "raw", "image transport: raw subscribes to image (sensor_msgs/Image), compressed to "
          "<resolved image topic>/compressed (sensor_msgs/CompressedImage); never both", choices=TRANSPORTS),
    Param("camera_info_matrix", "k", "intrinsics from CameraInfo K (raw image) or P (rectified image)",
          choices=("k", "p")),
    Param("min_confidence", -1.0, "no relative_pose or object_pose below this confidence (0-1); "
          "negative: the model's own threshold (Detector.confidence_threshold)", dynamic=True),
    Param("min_flag_score", 0.0, "no relative_pose or object_pose when the orientation flag's score (the "
          "probability that it is right, 0.5-1) is below this; 0: the confidence alone gates (what 0.8 holds "
          "back: docs/ros.md)", dynamic=True),
    Param("min_image_size", 32, "images whose shorter side is below this many pixels are rejected"),
    Param("time_jump_threshold", 1.0, "seconds: a frame stamped this much before the last processed one means "
          "the clock restarted (bag loop, simulation reset): the reference is reset and the frame processed; "
          "an older frame within it is dropped as out of order"),
    Param("loss_warn_share", 0.1, "/diagnostics turns WARN when this share (0-1) of the camera's frames, "
          "estimated from the stamps, never arrived"),
    Param("publish_markers", True, "publish visualization_msgs/MarkerArray on markers", dynamic=True),
    Param("object_size", 0.0, "longest side of the real object in metres: points and poses are published in "
          "metres; 0 keeps the model's units (the canonical object's longest side is 2)"),
    Param("marker_diameter", 0.0, "sphere size in output units; 0: 3% of the median keypoint depth", dynamic=True),
    Param("diagnostics_period", 1.0, "seconds between /diagnostics messages"),
    Param("autostart", True, "configure and activate at start (false: wait for the lifecycle services)"),
    Param("image_qos.reliability", "best_effort", "reliability of the image, image/compressed and camera_info "
          "subscriptions (best_effort matches every publisher)", choices=RELIABILITIES),
    Param("image_qos.depth", 1, "history depth of the input subscriptions (1: only the newest frame waits)"),
    Param("output_qos.reliability", "reliable", "reliability of the output publishers", choices=RELIABILITIES),
    Param("output_qos.depth", 10, "history depth of the output publishers"),
)
_D = {p.name: p.default for p in PARAMETERS}


@dataclass(frozen=True)
class NodeConfig:
    """Validated parameter values; field ``a_b`` is parameter ``a.b`` (see :data:`PARAMETERS`).

    Defaults are read from :data:`PARAMETERS`, so the two cannot drift apart. ``model``
    is resolved (an empty parameter becomes the shipped model's path).
    """

    model: Path
    device: str = _D["device"]
    precision: str = _D["precision"]
    onet_mirror: bool = _D["onet_mirror"]
    num_threads: int = _D["num_threads"]
    workers: int = _D["workers"]
    crop: str = _D["crop"]
    reference: str = _D["reference"]
    transport: str = _D["transport"]
    camera_info_matrix: str = _D["camera_info_matrix"]
    min_confidence: float = _D["min_confidence"]
    min_flag_score: float = _D["min_flag_score"]
    min_image_size: int = _D["min_image_size"]
    time_jump_threshold: float = _D["time_jump_threshold"]
    loss_warn_share: float = _D["loss_warn_share"]
    publish_markers: bool = _D["publish_markers"]
    object_size: float = _D["object_size"]
    marker_diameter: float = _D["marker_diameter"]
    diagnostics_period: float = _D["diagnostics_period"]
    autostart: bool = _D["autostart"]
    image_qos_reliability: str = _D["image_qos.reliability"]
    image_qos_depth: int = _D["image_qos.depth"]
    output_qos_reliability: str = _D["output_qos.reliability"]
    output_qos_depth: int = _D["output_qos.depth"]


def default_values() -> dict[str, Any]:
    """Parameter name -> default."""
    return dict(_D)


def unknown_parameter_error(name: str) -> str:
    """The one-line error for a parameter the node does not declare, naming the closest declared one."""
    if name in RENAMED:
        return f"parameter {name} no longer exists; use {RENAMED[name]}"
    close = difflib.get_close_matches(name, [p.name for p in PARAMETERS], n=1, cutoff=0.6)
    hint = f"; did you mean {close[0]}?" if close else f"; declared: {', '.join(p.name for p in PARAMETERS)}"
    return f"unknown parameter {name!r}{hint}"


def check_known(names: Iterable[str], extra: Iterable[str] = ()) -> None:
    """Raise ``ValueError`` for the first name that is neither declared nor in ``extra``.

    ``qos_overrides.*`` (the standard QoS override parameters) are always accepted.
    """
    known = {p.name for p in PARAMETERS} | set(extra)
    for name in sorted(names):
        if name not in known and not name.startswith("qos_overrides."):
            raise ValueError(unknown_parameter_error(name))


def empty_override_error(argv: Sequence[str]) -> str | None:
    """The one-line error for ``-p NAME:=`` with no value in ROS arguments (rcl refuses it
    with a traceback-sized message), or None when there is none."""
    args = list(argv)
    for flag, value in zip(args, args[1:], strict=False):
        if flag in ("-p", "--param") and ":=" in value:
            name, _, val = value.rpartition(":=")
            if not val.strip():
                name = name.rpartition(":")[2]
                what = "a model path, or leave it out for the shipped model" if name == "model" else "a value"
                return f"parameter {name}: empty value in '{flag} {value}'; give {what}"
    return None


def resolve_model(value: str) -> Path:
    """The model path the ``model`` parameter names (empty: the shipped model).

    Raises:
        ValueError: empty while kpn_core ships no model, or a path that does not exist.
    """
    if not value:
        if not SHIPPED_MODEL.is_file():
            raise ValueError(f"parameter model: not set and kpn_core ships no default model ({SHIPPED_MODEL}); "
                             "pass -p model:=PATH")
        return SHIPPED_MODEL
    path = Path(value).expanduser()
    if not path.exists():
        raise ValueError(f"parameter model: {value}: no such file or directory")
    return path


def parse_crop(value: str, height: int, width: int) -> tuple[int, int, int, int] | None:
    """The crop box of an H x W frame for a ``crop`` parameter value.

    Returns:
        None for ``center`` (kpn_core.predict's default, the largest centred square),
        (0, 0, W, H) for ``full``, or the given (x0, y0, w, h).
    Raises:
        ValueError: any other value.
    """
    if value == "center":
        return None
    if value == "full":
        return (0, 0, int(width), int(height))
    m = _BOX_RE.match(value)
    if not m or int(m.group(3)) == 0 or int(m.group(4)) == 0:
        raise ValueError(f"parameter crop: expected center, full or x0,y0,w,h with w, h > 0, got {value!r}")
    x0, y0, w, h = (int(g) for g in m.groups())
    return (x0, y0, w, h)


def params_file_error(path: str) -> str | None:
    """The one-line error for a ``--params-file`` that rcl would refuse with a parse trace:
    unreadable, not YAML, or a parameter with no value (``device:``). None when it is fine."""
    import yaml  # a dependency of rclpy

    try:
        with open(path) as f:
            root = yaml.compose(f)
    except (OSError, yaml.YAMLError) as e:
        return f"--params-file {path}: {str(e).splitlines()[0]}"

    def walk(node, keys: list[str]) -> str | None:
        if isinstance(node, yaml.MappingNode):
            for k, v in node.value:
                if isinstance(v, yaml.ScalarNode) and v.tag.endswith(":null"):
                    name = ".".join(keys[2:] + [k.value]) if len(keys) >= 2 else k.value
                    return (f"--params-file {path}: parameter {name} has no value (line {k.start_mark.line + 1}); "
                            "give it one or remove the line")
                found = walk(v, keys + [k.value])
                if found:
                    return found
        return None

    return walk(root, []) if root is not None else None


def ros_args_error(argv: Sequence[str]) -> str | None:
    """:func:`empty_override_error`, then :func:`params_file_error` of every ``--params-file``."""
    args = list(argv)
    error = empty_override_error(args)
    for flag, value in zip(args, args[1:], strict=False):
        if error:
            break
        if flag == "--params-file":
            error = params_file_error(value)
    return error


def parse_config(values: dict[str, Any]) -> NodeConfig:
    """Validate parameter values (name -> value, defaults filled in) into a NodeConfig.

    Raises:
        ValueError: ``parameter NAME: ...`` for the first invalid value, or the
            :func:`unknown_parameter_error` of an undeclared name.
    """
    check_known(values)
    v = {**_D, **values}
    for p in PARAMETERS:
        if p.choices is not None and v[p.name] not in p.choices:
            raise ValueError(f"parameter {p.name}: expected one of {', '.join(p.choices)}, got {v[p.name]!r}")
    if not _DEVICE_RE.match(v["device"]):
        raise ValueError(f"parameter device: expected cpu, cuda or cuda:N, got {v['device']!r}")
    parse_crop(v["crop"], 1, 1)  # syntax only; the box may reach past any frame (filled with black)
    for name in ("image_qos.depth", "output_qos.depth", "min_image_size", "workers"):
        if v[name] < 1:
            raise ValueError(f"parameter {name}: must be at least 1, got {v[name]}")
    if v["num_threads"] < 0:
        raise ValueError(f"parameter num_threads: must be >= 0, got {v['num_threads']}")
    for name in ("diagnostics_period", "time_jump_threshold"):
        if not v[name] > 0:
            raise ValueError(f"parameter {name}: must be > 0, got {v[name]}")
    if v["object_size"] < 0:
        raise ValueError(f"parameter object_size: must be >= 0 metres, got {v['object_size']}")
    if v["marker_diameter"] < 0:
        raise ValueError(f"parameter marker_diameter: must be >= 0, got {v['marker_diameter']}")
    if not v["min_confidence"] <= 1:
        raise ValueError(f"parameter min_confidence: must be <= 1 (negative: the model's threshold), "
                         f"got {v['min_confidence']}")
    if not 0 <= v["min_flag_score"] <= 1:
        raise ValueError(f"parameter min_flag_score: must be in [0, 1], got {v['min_flag_score']}")
    if not 0 < v["loss_warn_share"] <= 1:
        raise ValueError(f"parameter loss_warn_share: must be in (0, 1], got {v['loss_warn_share']}")
    fields = {p.field: type(p.default)(v[p.name]) for p in PARAMETERS}
    fields["model"] = resolve_model(v["model"])
    return NodeConfig(**fields)


def worker_plan(workers: int, num_threads: int, device: str, cores: int) -> int | None:
    """The torch CPU threads to set for ``workers`` frames at once, or None to keep torch's default.

    Args:
        workers, num_threads: the parameters (``num_threads`` 0: automatic).
        device: the ``device`` parameter.
        cores: CPU cores this process may use (``len(os.sched_getaffinity(0))``).
    Returns:
        ``num_threads`` when given; with several workers on the CPU, the cores shared out
        between them (several workers each with every core's threads would oversubscribe
        the cores); otherwise None (one worker, or a GPU).
    """
    if num_threads:
        return num_threads
    if workers > 1 and not device.startswith("cuda"):
        return max(1, max(1, cores) // workers)
    return None


def params_yaml(node_name: str = "/**") -> str:
    """The parameter file listing every parameter with its default and description
    (what ``config/keypoint_node.yaml`` ships; a test keeps the two equal)."""
    lines = [
        "# Every parameter of the kpn_ros keypoint node, with its default (docs/ros.md).",
        "#   ros2 run kpn_ros keypoint_node --ros-args --params-file PREFIX/share/kpn_ros/config/keypoint_node.yaml",
        "# Generated from kpn_ros/config.py (PARAMETERS): python -m kpn_ros.config > kpn_ros/config/keypoint_node.yaml",
        f"{json.dumps(node_name)}:",
        "  ros__parameters:",
    ]
    groups: dict[str, list[Param]] = {}
    for p in PARAMETERS:
        groups.setdefault(p.name.partition(".")[0] if "." in p.name else "", []).append(p)
    for p in PARAMETERS:
        if "." in p.name:
            continue
        lines += _yaml_entry(p, p.name, "    ")
    for group, params in groups.items():
        if not group:
            continue
        lines.append(f"    {group}:")
        for p in params:
            lines += _yaml_entry(p, p.name.partition(".")[2], "      ")
    return "\n".join(lines) + "\n"


def _yaml_entry(p: Param, key: str, indent: str) -> list[str]:
    text = p.description + (" (dynamic)" if p.dynamic else "")
    out = [f"{indent}# {line}" for line in textwrap.wrap(text, 110 - len(indent))]
    value = p.default
    if isinstance(value, bool):
        literal = "true" if value else "false"
    elif isinstance(value, str):
        literal = json.dumps(value)
    else:
        literal = repr(value)
    return out + [f"{indent}{key}: {literal}"]


if __name__ == "__main__":
    sys.stdout.write(params_yaml())
