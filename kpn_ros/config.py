"""The node's parameters: names, defaults, descriptions and validation, in one place.

:data:`PARAMETERS` is what the node declares (each with a ParameterDescriptor built
from it); :func:`parse_config` turns the values it gets back into a
:class:`NodeConfig` or raises ``ValueError`` naming the parameter and the value.
Nothing here needs a running ROS graph, so it is tested on its own.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import kpn_core
from kpn_core import fast

#: The model kpn_core ships (package data); the default of ``model`` when it exists.
SHIPPED_MODEL = Path(kpn_core.__file__).resolve().parent / "models" / "default.safetensors"
#: Inference paths of kpn_core.fast; ``auto`` picks the fastest one for the device.
PRECISIONS: tuple[str, ...] = tuple(getattr(fast, "PRECISIONS", ("fp32",)))
DEFAULT_PRECISION = "auto" if "auto" in PRECISIONS else "fp32"

REFERENCE_MODES = ("previous", "first")
RELIABILITIES = ("best_effort", "reliable")
_DEVICE_RE = re.compile(r"^(cpu|cuda|cuda:\d+)$")
_BOX_RE = re.compile(r"^\s*(-?\d+)\s*,\s*(-?\d+)\s*,\s*(\d+)\s*,\s*(\d+)\s*$")


@dataclass(frozen=True)
class Param:
    """One declared parameter: default (its type is the parameter's type), help text,
    and whether it may change while the node runs."""

    name: str
    default: Any
    description: str
    dynamic: bool = False
    choices: tuple[str, ...] | None = None


PARAMETERS: tuple[Param, ...] = (
    Param("model", str(SHIPPED_MODEL) if SHIPPED_MODEL.is_file() else "",
          "model file (.safetensors) or run directory; empty: the model shipped with kpn_core"),
    Param("device", "cpu", "torch device: cpu, cuda or cuda:N"),
    Param("precision", DEFAULT_PRECISION, "inference path of kpn_core.fast: " + ", ".join(PRECISIONS),
          choices=PRECISIONS),
    Param("num_threads", 0, "torch CPU threads; 0 keeps torch's default"),
    Param("crop", "center", "object region given to the network: center (largest centred square), "
          "full (whole frame, resized without keeping the aspect ratio) or x0,y0,w,h in input pixels"),
    Param("reference", "previous", "relative_pose is from this frame to the current one: previous | first "
          "(first: the first frame after start or ~/reset_reference)", dynamic=True, choices=REFERENCE_MODES),
    Param("use_compressed", False, "also subscribe to image/compressed (sensor_msgs/CompressedImage)"),
    Param("camera_info_matrix", "k", "intrinsics from CameraInfo K (raw image) or P (rectified image)",
          choices=("k", "p")),
    Param("publish_markers", True, "publish visualization_msgs/MarkerArray on markers", dynamic=True),
    Param("object_size", 0.0, "longest side of the real object in metres: points and poses are published in "
          "metres; 0 keeps the model's units (the canonical object's longest side is 2)"),
    Param("marker_diameter", 0.0, "sphere size in output units; 0: 3% of the median keypoint depth", dynamic=True),
    Param("diagnostics_period", 1.0, "seconds between /diagnostics messages"),
    Param("image_qos.reliability", "best_effort", "reliability of the image, image/compressed and camera_info "
          "subscriptions (best_effort matches every publisher)", choices=RELIABILITIES),
    Param("image_qos.depth", 1, "history depth of the input subscriptions (1: only the newest frame waits)"),
    Param("output_qos.reliability", "reliable", "reliability of the output publishers", choices=RELIABILITIES),
    Param("output_qos.depth", 10, "history depth of the output publishers"),
)


@dataclass(frozen=True)
class NodeConfig:
    """Validated parameter values (see :data:`PARAMETERS` for their meaning)."""

    model: Path
    device: str = "cpu"
    precision: str = DEFAULT_PRECISION
    num_threads: int = 0
    crop: str = "center"
    reference: str = "previous"
    use_compressed: bool = False
    camera_info_matrix: str = "k"
    publish_markers: bool = True
    object_size: float = 0.0
    marker_diameter: float = 0.0
    diagnostics_period: float = 1.0
    image_reliability: str = "best_effort"
    image_depth: int = 1
    output_reliability: str = "reliable"
    output_depth: int = 10


def default_values() -> dict[str, Any]:
    """Parameter name -> default."""
    return {p.name: p.default for p in PARAMETERS}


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


def parse_config(values: dict[str, Any]) -> NodeConfig:
    """Validate parameter values (name -> value, defaults filled in) into a NodeConfig.

    Raises:
        ValueError: ``parameter NAME: ...`` for the first invalid value.
    """
    v = {**default_values(), **values}
    unknown = set(v) - {p.name for p in PARAMETERS}
    if unknown:
        raise ValueError(f"unknown parameters: {sorted(unknown)}")
    for p in PARAMETERS:
        if p.choices is not None and v[p.name] not in p.choices:
            raise ValueError(f"parameter {p.name}: expected one of {', '.join(p.choices)}, got {v[p.name]!r}")
    if not _DEVICE_RE.match(v["device"]):
        raise ValueError(f"parameter device: expected cpu, cuda or cuda:N, got {v['device']!r}")
    parse_crop(v["crop"], 1, 1)  # syntax only; the box may reach past any frame (filled with black)
    for name in ("image_qos.depth", "output_qos.depth"):
        if v[name] < 1:
            raise ValueError(f"parameter {name}: must be at least 1, got {v[name]}")
    if v["num_threads"] < 0:
        raise ValueError(f"parameter num_threads: must be >= 0, got {v['num_threads']}")
    if not v["diagnostics_period"] > 0:
        raise ValueError(f"parameter diagnostics_period: must be > 0, got {v['diagnostics_period']}")
    if v["object_size"] < 0:
        raise ValueError(f"parameter object_size: must be >= 0 metres, got {v['object_size']}")
    if v["marker_diameter"] < 0:
        raise ValueError(f"parameter marker_diameter: must be >= 0, got {v['marker_diameter']}")
    return NodeConfig(
        model=resolve_model(v["model"]),
        device=v["device"],
        precision=v["precision"],
        num_threads=int(v["num_threads"]),
        crop=v["crop"],
        reference=v["reference"],
        use_compressed=bool(v["use_compressed"]),
        camera_info_matrix=v["camera_info_matrix"],
        publish_markers=bool(v["publish_markers"]),
        object_size=float(v["object_size"]),
        marker_diameter=float(v["marker_diameter"]),
        diagnostics_period=float(v["diagnostics_period"]),
        image_reliability=v["image_qos.reliability"],
        image_depth=int(v["image_qos.depth"]),
        output_reliability=v["output_qos.reliability"],
        output_depth=int(v["output_qos.depth"]),
    )
