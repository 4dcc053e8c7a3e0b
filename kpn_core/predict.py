"""Keypoints for images of any size: the one Python entry point, :class:`Detector`.

    from kpn_core.predict import Detector
    det = Detector.from_checkpoint("runs/cars/model", device="cpu")
    pred = det(rgb)                    # (H, W, 3) uint8 RGB, any size
    pred.uv, pred.z, pred.points_cam   # (N, 2) input pixels, (N,), (N, 3) camera frame
    T_b_a, rms = kpn_core.pose.pose_from_keypoints(det(rgb_a), det(rgb_b))

**Crop policy.** The network sees an S x S image (S = the model's ``image_size``). An
input image is cut to a crop box ``(x0, y0, w, h)`` in input pixels (integers; the
default is the largest centred square, ``s = min(H, W)``, ``x0 = (W - s) // 2``,
``y0 = (H - s) // 2``), then resized to S x S. A box may reach past the image border
(e.g. a detector box with margin): the outside is filled with black, the background
of the renders. Keypoints map back to input pixels with the inverse of that affine
map (pixel-centre convention of kpn_core.geometry)::

    u_input = (u_model + 0.5) * w / S - 0.5 + x0          (same for v with h, y0)

and the intrinsics the network saw are ``scale_intrinsics(crop_intrinsics(K, x0, y0),
S / w, S / h)``. The crop map itself is kpn_core.crops.

**Intrinsics and depth.** With ``K`` given (intrinsics of the input image), 3D points
are in that camera's frame. Without it, the model's default intrinsics (the camera
it was trained with, at S x S) are assumed for the network input and mapped back to
the input image (``intrinsics_source = "model_default"``). The network predicts depth
from apparent size under its training focal length ``f_train``; a camera whose crop
has focal length ``f`` (geometric mean of fx, fy at S x S) sees the same pixels at
``f / f_train`` times that distance, while the object's relief (its points' depths about
their mean) is what it is: ``z = depth_at_focal(z_net, f / f_train)`` (kpn_core.geometry;
``depth_scale`` is the ratio).
Units are object units (the canonical object's longest side is 2), not metres.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from .checkpoint import SHIPPED_MODEL, load_model
from .confidence import ConfidenceModel, output_features
from .config import DEFAULT_FOV_DEG
from .crops import (  # square_box_around: documented as kpn_core.predict.square_box_around (docs/usage.md)
    Crop,
    centre_square_crop,
    crop_and_resize,
    input_to_model_K,
    model_to_input_K,
    model_to_input_uv,
    square_box_around,  # noqa: F401
    validate_crop,
)
from .data import read_rgb
from .fast import compile_for_inference
from .geometry import depth_at_focal, intrinsics_from_fov, mean_focal, unproject
from .hardware import resolve_device
from .model import KeypointNet
from .object_pose import object_pose, template_from_info
from .pose import object_pose_covariance

log = logging.getLogger(__name__)

MAX_CROP_FACTOR = 4  # a crop box may reach past the image (black fill), but not by more than this
MIN_INPUT_SIDE = 8  # smaller inputs hold no object the network can see (a 1x1 image would be upscaled to S x S)


# ----------------------------------------------------------------------------- results


@dataclass
class Prediction:
    """Keypoints of one image.

    Attributes:
        uv: (N, 2) keypoint pixels in the INPUT image (pixel-centre convention).
        z: (N,) depth in the camera frame of ``K`` (``points_cam[:, 2]``), object units.
        points_cam: (N, 3) OpenCV camera-frame points; ``project(points_cam, K) == uv``.
        flag: orientation flag the keypoint network was given (from the O-Net; 0 without one).
        K: (3, 3) intrinsics of the input image used for ``points_cam``.
        intrinsics_source: ``"given"`` or ``"model_default"``.
        crop: (x0, y0, w, h) box of the input that the network saw.
        depth_scale: ``f / f_train``, the factor on the network's mean depth (see module doc).
        image_size: (H, W) of the input image.
        uv_model: (N, 2) keypoint pixels in the S x S network input.
        confidence: in [0, 1], ``object_score * flag_score`` (kpn_core.confidence): whether
            an object of the model's category is in the crop and its keypoints can be trusted.
        object_score: probability that the crop shows an object of the category.
        flag_score: probability that the O-Net's orientation flag is right (1 without an O-Net).
        object_pose: (4, 4) ``cam_from_object`` in the camera of ``K`` (object units), from
            the model's keypoint template (kpn_core.object_pose); None without a template.
        object_pose_cov: (6, 6) its covariance, (tx, ty, tz, rx, ry, rz) as ROS
            PoseWithCovariance (:func:`kpn_core.pose.object_pose_covariance`); None without a template.
    """

    uv: np.ndarray
    z: np.ndarray
    points_cam: np.ndarray
    flag: int
    K: np.ndarray
    intrinsics_source: str
    crop: Crop
    depth_scale: float
    image_size: tuple[int, int]
    uv_model: np.ndarray = field(repr=False)
    confidence: float = 1.0
    object_score: float = 1.0
    flag_score: float = 1.0
    object_pose: np.ndarray | None = None
    object_pose_cov: np.ndarray | None = field(default=None, repr=False)

    @property
    def num_keypoints(self) -> int:
        return len(self.uv)

    def scaled(self, factor: float) -> Prediction:
        """The same keypoints with 3D quantities multiplied by ``factor`` (e.g. to metres).

        The network's depth is in object units (the canonical object's longest side is
        2); for a real object whose longest side is L metres, ``factor = L / 2``. Pixels
        are unchanged and ``project(points_cam, K) == uv`` still holds.
        """
        if not factor > 0:
            raise ValueError(f"scale factor must be positive, got {factor}")
        pose, cov = self.object_pose, self.object_pose_cov
        if pose is not None:
            pose = pose.copy()
            pose[:3, 3] *= factor
            cov = cov.copy()
            cov[:3, :] *= factor
            cov[:, :3] *= factor
        return dataclasses.replace(
            self, z=self.z * factor, points_cam=self.points_cam * factor, object_pose=pose, object_pose_cov=cov
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (plain lists and numbers)."""
        return {
            "image_size": [int(s) for s in self.image_size],
            "flag": int(self.flag),
            "uv": self.uv.tolist(),
            "z": self.z.tolist(),
            "points_cam": self.points_cam.tolist(),
            "K": self.K.tolist(),
            "intrinsics_source": self.intrinsics_source,
            "crop": [int(c) for c in self.crop],
            "depth_scale": float(self.depth_scale),
            "confidence": float(self.confidence),
            "object_score": float(self.object_score),
            "flag_score": float(self.flag_score),
            "object_pose": None if self.object_pose is None else self.object_pose.tolist(),
            "object_pose_cov": None if self.object_pose_cov is None else self.object_pose_cov.tolist(),
        }


def _check_image(image: Any, where: str) -> np.ndarray:
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        desc = f"{image.dtype} array of shape {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
        raise ValueError(f"{where}: expected an (H, W, 3) uint8 RGB array, got a {desc}")
    if min(image.shape[:2]) < MIN_INPUT_SIDE:
        raise ValueError(
            f"{where}: a {image.shape[1]}x{image.shape[0]} image is too small to predict on "
            f"(each side must be at least {MIN_INPUT_SIDE} pixels)"
        )
    return image


def _check_K(K: Any, where: str) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    pinhole = K.shape == (3, 3) and np.all(np.isfinite(K)) and np.allclose(K[2], [0, 0, 1])
    if not pinhole or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(
            f"{where}: K must be a finite 3x3 [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {K.tolist()}"
        )
    return K


# ----------------------------------------------------------------------------- the detector


class Detector:
    """A trained KeypointNet wrapped for images of any size.

    Call it with one (H, W, 3) uint8 RGB image or a list of them; see the module
    docstring for the crop policy and the intrinsics. ``onet_mirror``: the orientation
    flag from the O-Net's points averaged with those of the mirrored crop
    (:func:`kpn_core.model.mirror_averaged_uv`: fewer flips, twice the O-Net's cost).

    Attributes:
        size: S, the side of the network input.
        num_keypoints: N.
        K_model: (3, 3) intrinsics assumed for the S x S network input (the training camera).
        info: the checkpoint's info dict (training config, step, ...).
    """

    def __init__(
        self,
        model: KeypointNet,
        info: dict | None = None,
        device: str | torch.device = "cpu",
        precision: str = "auto",
        batch_size: int = 16,
        onet_mirror: bool = False,
    ):
        self.model = model
        self.info = dict(info or {})
        self.device = resolve_device(device)  # a one-line error for cuda without a GPU
        self.precision = precision
        self.batch_size = int(batch_size)
        self.size = int(model.cfg.image_size)
        self.num_keypoints = int(model.cfg.num_keypoints)
        self.K_model = default_model_intrinsics(self.size, self.info)
        self.template = template_from_info(self.info, self.num_keypoints)  # (N, 3) float64, or None
        self.confidence_model = ConfidenceModel.from_info(self.info)
        self.confidence_threshold = float(self.confidence_model.threshold)
        self.onet_mirror = bool(onet_mirror)
        self._fn = compile_for_inference(model, self.device, precision, onet_mirror=self.onet_mirror)

    @classmethod
    def from_checkpoint(
        cls,
        path: str | os.PathLike = SHIPPED_MODEL,
        device: str | torch.device = "cpu",
        precision: str = "auto",
        batch_size: int = 16,
        onet_mirror: bool = False,
    ) -> Detector:
        """Load ``RUN/model``, ``RUN/model.safetensors`` or a run directory ``RUN`` (default: the shipped
        car model, kpn_core/models/default.safetensors)."""
        model, info = load_model(path, device="cpu")
        return cls(model, info, device=device, precision=precision, batch_size=batch_size, onet_mirror=onet_mirror)

    def __call__(self, images, K=None, crop=None):
        """Keypoints of one image or a list of images.

        Args:
            images: (H, W, 3) uint8 RGB, or a list of them (sizes may differ).
            K: None (model default intrinsics), one (3, 3) for all images, or a list
                with one (3, 3) or None per image. Intrinsics of the INPUT image.
            crop: None (centred square), one (x0, y0, w, h) for all images, or a list.
        Returns:
            a :class:`Prediction`, or a list of them for a list input.
        """
        single = isinstance(images, np.ndarray)
        imgs = [images] if single else list(images)
        n = len(imgs)
        Ks = _per_image(K, n, "K", single_shape=(3, 3))
        crops = _per_image(crop, n, "crop", single_shape=(4,))
        preds = self.predict_batch(imgs, Ks, crops)
        return preds[0] if single else preds

    def predict_paths(self, paths: Sequence[str | os.PathLike], K=None, crop=None) -> list[Prediction]:
        """Read image files (ValueError naming an unreadable one) and predict each."""
        return self([read_rgb(p) for p in paths], K=K, crop=crop)

    def predict_batch(self, images: list[np.ndarray], Ks: list, crops: list) -> list[Prediction]:
        """Predict a list of images, ``batch_size`` network inputs at a time.

        ``Ks`` and ``crops`` hold one entry (or None) per image.
        """
        for name, values in (("Ks", Ks), ("crops", crops)):
            if len(values) != len(images):
                raise ValueError(f"{name}: got {len(values)} values for {len(images)} images")
        if not images:
            return []
        prepared = []
        for i, (img, K, crop) in enumerate(zip(images, Ks, crops, strict=True)):
            where = f"image {i}"
            img = _check_image(img, where)
            H, W = img.shape[:2]
            box = centre_square_crop(H, W) if crop is None else validate_crop(crop, f"{where}: crop")
            if max(box[2], box[3]) > MAX_CROP_FACTOR * max(H, W):  # checked before the padded copy is allocated
                raise ValueError(
                    f"{where}: crop {box[2]}x{box[3]} is more than {MAX_CROP_FACTOR} times the {W}x{H} image"
                )
            prepared.append((img, None if K is None else _check_K(K, where), box))
        out: list[Prediction] = []
        for start in range(0, len(prepared), self.batch_size):
            chunk = prepared[start : start + self.batch_size]
            batch = np.stack([crop_and_resize(img, box, self.size) for img, _, box in chunk])
            x = torch.from_numpy(batch).permute(0, 3, 1, 2).float().div_(255.0)  # (B, 3, S, S)
            res = self._fn(x)
            scores = self._scores(res)
            uv, z, flag = (res[k].detach().cpu().double().numpy() for k in ("uv", "z", "flag"))
            bad = ~(np.isfinite(uv).all(axis=(1, 2)) & np.isfinite(z).all(axis=1) & np.isfinite(flag))
            if bad.any():
                raise ValueError(
                    f"image {start + int(np.argmax(bad))}: the model produced non-finite keypoints "
                    f"(are its weights finite?)"
                )
            for j, (img, K, box) in enumerate(chunk):
                pred = self._finish(uv[j], z[j], flag[j], img.shape[:2], K, box)
                out.append(self._with_trust(pred, {k: float(v[j]) for k, v in scores.items()}))
        return out

    def _scores(self, res: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Confidence scores of a batch of network outputs (at the network's input resolution)."""
        feats = output_features(res, self.K_model, self.size, self.template, self.model.cfg.depth_offset)
        return self.confidence_model.scores(feats)

    def _with_trust(self, pred: Prediction, scores: dict[str, float]) -> Prediction:
        """The prediction with its scores and, when the model has a template, its object pose."""
        pose = cov = None
        if self.template is not None:
            T, rms = object_pose(torch.from_numpy(pred.points_cam), self.template)
            pose = T.numpy()
            cov = object_pose_covariance(self.template.numpy(), pose, float(rms), 1.0 - scores["flag_score"])
        return dataclasses.replace(pred, **scores, object_pose=pose, object_pose_cov=cov)

    def _finish(self, uv_model: np.ndarray, z_net: np.ndarray, flag: float, hw, K_input, box: Crop) -> Prediction:
        if K_input is None:
            source, K_in, K_net = "model_default", model_to_input_K(self.K_model, box, self.size), self.K_model
        else:
            source, K_in, K_net = "given", K_input, input_to_model_K(K_input, box, self.size)
        depth_scale = float(mean_focal(K_net) / mean_focal(self.K_model))
        z = depth_at_focal(z_net, depth_scale)
        uv = model_to_input_uv(uv_model, box, self.size)
        pts = unproject(uv, z, K_in)
        return Prediction(
            uv, z, pts, int(round(float(flag))), K_in, source, box, float(depth_scale), tuple(hw), uv_model
        )


def _per_image(value, n: int, what: str, single_shape: tuple[int, ...]) -> list:
    """One value for all images, or a list with one (or None) per image."""
    if value is None:
        return [None] * n
    try:
        single = np.asarray(value, dtype=np.float64).shape == single_shape
    except (TypeError, ValueError):  # a ragged list, e.g. [None, (0, 0, 64, 64)]
        single = False
    if single:
        return [value] * n
    values = list(value)
    if len(values) != n:
        raise ValueError(f"{what}: got {len(values)} values for {n} images")
    return values


def default_model_intrinsics(size: int, info: dict | None = None) -> np.ndarray:
    """Intrinsics of the S x S network input the model was trained with.

    Read from the checkpoint info when it says: ``info["intrinsics"]`` (a 3x3 list at
    S x S) or ``info["fov_deg"]`` (horizontal field of view); otherwise
    ``kpn_core.config.DEFAULT_FOV_DEG``, the renderer's camera.

    Returns:
        (3, 3) float64.
    """
    info = info or {}
    if info.get("intrinsics") is not None:
        return _check_K(info["intrinsics"], "checkpoint info 'intrinsics'")
    fov = float(info.get("fov_deg", DEFAULT_FOV_DEG))
    return intrinsics_from_fov(fov, size, size).numpy()
