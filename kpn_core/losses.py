"""KeypointNet's training objectives, one small pure function each.

Conventions are those of :mod:`kpn_core.geometry`: OpenCV camera frames, pixels
with (0, 0) at the centre of the top-left pixel, ``T_b_a`` maps camera-a points to
camera b. 3D quantities are in object units (longest side of the object is 2), so
``separation_delta`` and ``pose_noise`` mean the same at every image size.

Pixel errors are divided by the half image size ``(W / 2, H / 2)``: that is the
reference implementation's [-1, 1] image coordinates, so the loss weights do not
depend on the resolution. Reductions follow the authors' TensorFlow code: per-view
terms are summed over the two views of a pair, keypoint and batch dimensions are
averaged.

``total_loss`` combines the unsupervised terms with the paper's weights;
``supervised_loss`` is the baseline's L2 loss to ground-truth landmarks.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .config import LossConfig
from .geometry import invert_rigid, pixel_grid, procrustes, project, transform_points, unproject

# ----------------------------------------------------------------------------- helpers


def half_size(height: int, width: int, like: Tensor) -> Tensor:
    """(2,) tensor ``(W / 2, H / 2)``: divides pixel offsets into [-1, 1] image units."""
    return torch.tensor([width / 2.0, height / 2.0], dtype=like.dtype, device=like.device)


def safe_sqrt(x: Tensor, eps: float = 1e-30) -> Tensor:
    """sqrt(x) with a zero (not infinite) gradient where ``x <= eps``.

    The two-``where`` form keeps the unselected branch finite, so no NaN leaks into
    the backward pass (``where`` alone multiplies an infinite gradient by zero).
    """
    positive = x > eps
    return torch.where(positive, torch.sqrt(torch.where(positive, x, torch.ones_like(x))), torch.zeros_like(x))


def keypoints_3d(uv: Tensor, z: Tensor, K: Tensor) -> Tensor:
    """Camera-frame 3D keypoints from pixels and depth.

    Args:
        uv: (B, N, 2) pixels; z: (B, N) camera depth; K: (B, 3, 3).
    Returns:
        (B, N, 3) points in the camera frame.
    """
    return unproject(uv, z, K)


# ----------------------------------------------------------------------------- losses


#: consistency_loss projects points from no nearer than this share of the view's mean depth.
MIN_DEPTH_RATIO = 0.1


def consistency_loss(
    uv_a: Tensor,
    z_a: Tensor,
    uv_b: Tensor,
    z_b: Tensor,
    K_a: Tensor,
    K_b: Tensor,
    T_b_a: Tensor,
    image_hw: tuple[int, int],
) -> Tensor:
    """Symmetric multi-view consistency (paper Sec. 4.1), in image space only.

    View a's keypoints are lifted with their depth, moved into camera b with the
    known ``T_b_a`` and projected; their squared distance to view b's keypoints is
    averaged over keypoints and the batch. The same is done from b to a and the two
    directions are summed (as the reference code: twice the paper's ``1 / (2N)`` form). No stop-gradients: both views'
    predictions receive gradient from both directions. A point lifted nearer to the other
    camera than a tenth of that view's mean depth in the pair (:data:`MIN_DEPTH_RATIO`), or
    behind it, is projected from that depth, so that a wild depth costs a large but bounded
    error instead of one that swamps the step's gradient; farther points are untouched.

    Args:
        uv_a, uv_b: (B, N, 2) pixels; z_a, z_b: (B, N) depths.
        K_a, K_b: (B, 3, 3) intrinsics; T_b_a: (B, 4, 4) camera a -> camera b.
        image_hw: (H, W) of the images, for the [-1, 1] normalisation.
    Returns:
        () scalar, in squared [-1, 1] image units.
    """
    scale = half_size(*image_hw, like=uv_a)
    T_a_b = invert_rigid(T_b_a)
    near_b = MIN_DEPTH_RATIO * z_b.detach().mean(-1)[:, None, None]  # (B, 1, 1), against (B, N, 1) depths
    near_a = MIN_DEPTH_RATIO * z_a.detach().mean(-1)[:, None, None]
    a_in_b = project(transform_points(T_b_a, unproject(uv_a, z_a, K_a)), K_b, eps=near_b)
    b_in_a = project(transform_points(T_a_b, unproject(uv_b, z_b, K_b)), K_a, eps=near_a)
    err_b = (((a_in_b - uv_b) / scale) ** 2).sum(-1).mean()
    err_a = (((b_in_a - uv_a) / scale) ** 2).sum(-1).mean()
    return err_a + err_b


def rigidity_loss(points_a: Tensor, points_b: Tensor, R_b_a: Tensor) -> Tensor:
    """3D consistency: the shape of view a's keypoints, turned by the true rotation, against b's.

    Each set is centred and divided by its RMS distance to its centre (``s = sqrt(mean_i
    ||a_i - mean(a)||^2)``), and the loss is ``mean_i ||R_b_a a^_i - b^_i||^2`` averaged over
    the batch: zero when the two views' keypoints are one rigid set of points, whatever
    distance and size the network gives each view, and blind to scale, so that it pays
    neither to shrink the keypoints nor to spread them. The image-space consistency loss sees
    a depth error only through the parallax it makes, small at a narrow lens; this term sees
    it whole. Not in the paper (weight 0 keeps it out).

    Args:
        points_a, points_b: (B, N, 3) keypoints in cameras a and b.
        R_b_a: (B, 3, 3) true rotation of camera a's frame into camera b's.
    Returns:
        () scalar in [0, 4], dimensionless.
    """

    def shape(p: Tensor) -> Tensor:
        c = p - p.mean(dim=-2, keepdim=True)
        return c / safe_sqrt((c**2).sum(-1).mean(-1, keepdim=True)).clamp(min=1e-6).unsqueeze(-1)

    a, b = shape(points_a), shape(points_b)
    return ((a @ R_b_a.to(a.dtype).transpose(-1, -2) - b) ** 2).sum(-1).mean()


def rotation_angle_loss(R_hat: Tensor, R: Tensor) -> Tensor:
    """The paper's pose loss ``2 asin(min(1, ||R_hat - R||_F / (2 sqrt 2)))`` per item.

    For rotations ``||R_hat - R||_F = 2 sqrt(2) sin(theta / 2)``, so this is exactly the
    angle theta of ``R^T R_hat``. Computed as ``2 atan2(s, sqrt(1 - s^2))`` with guarded
    square roots: the same values, but finite gradients at ``R_hat == R`` (where the
    norm's sqrt has an infinite derivative) and at ``s = 1`` (where asin's has). At
    theta = 0 the gradient is zero (a valid subgradient of the cone |theta|); beyond
    the clamp it is zero, as with the reference's ``min``.

    Args:
        R_hat, R: (*, 3, 3).
    Returns:
        (*,) radians in [0, pi].
    """
    frob_sq = ((R_hat - R) ** 2).sum(dim=(-2, -1))
    s_sq = (frob_sq / 8.0).clamp(max=1.0)  # sin^2(theta / 2)
    return 2.0 * torch.atan2(safe_sqrt(s_sq), safe_sqrt(1.0 - s_sq))


def _standin_points(n: int, like: Tensor) -> Tensor:
    """(n, 3) fixed points whose centred covariance has distinct singular values (n >= 3)."""
    t = torch.linspace(0.0, 1.0, n, dtype=like.dtype, device=like.device)
    return torch.stack([3.0 * t, 2.0 * t**2, t**3], dim=-1)


def well_conditioned(points_a: Tensor, points_b: Tensor, rel_gap: float = 1e-6) -> Tensor:
    """Whether the Procrustes SVD of each pair of sets has a finite backward pass.

    The SVD's gradient divides by differences of squared singular values of the
    cross-covariance, so sets whose singular values (nearly) coincide, e.g. all
    keypoints collapsed to one point, must not be differentiated through.

    Args:
        points_a, points_b: (B, N, 3).
    Returns:
        (B,) bool.
    """
    with torch.no_grad():
        a = points_a.double() - points_a.double().mean(dim=-2, keepdim=True)
        b = points_b.double() - points_b.double().mean(dim=-2, keepdim=True)
        s = torch.linalg.svdvals(b.transpose(-1, -2) @ a)  # (B, 3), descending
        gap = torch.minimum(s[..., 0] - s[..., 1], s[..., 1] - s[..., 2])
        return (gap > rel_gap * s[..., 0]) & (s[..., 0] > 1e-12) & torch.isfinite(s).all(dim=-1)


def estimate_rotation(points_a: Tensor, points_b: Tensor) -> Tensor:
    """Procrustes rotation ``R_b_a`` with a guard against degenerate sets.

    Well-conditioned items go through :func:`kpn_core.geometry.procrustes` (float64
    SVD) with gradient. Degenerate items (see :func:`well_conditioned`) get the same
    forward value but no gradient: the differentiable path sees a fixed stand-in set
    instead, so their zero gradient is finite rather than NaN.

    Args:
        points_a, points_b: (B, N, 3) corresponding points, N >= 3.
    Returns:
        (B, 3, 3) float64 rotations with ``points_b ~ R points_a + t``.
    """
    if points_a.shape[-2] < 3:
        raise ValueError(f"relative pose needs at least 3 keypoints, got {points_a.shape[-2]}")
    a, b = points_a.double(), points_b.double()
    ok = well_conditioned(a, b).view(-1, 1, 1)
    stand_in = _standin_points(a.shape[-2], a).expand_as(a)
    R_live = procrustes(torch.where(ok, a, stand_in), torch.where(ok, b, stand_in))[..., :3, :3]
    R_dead = procrustes(a.detach(), b.detach())[..., :3, :3]
    return torch.where(ok, R_live, R_dead)


def pose_loss(
    points_a: Tensor,
    points_b: Tensor,
    R_b_a: Tensor,
    noise_std: float,
    generator: torch.Generator | None = None,
    draws: int = 1,
) -> Tensor:
    """Relative-pose loss (paper Sec. 4.2): angle between Procrustes and true rotation.

    Gaussian noise of std ``noise_std`` (object units) is added to both keypoint
    sets before the alignment, which keeps the problem well posed and rewards
    keypoints that are spread out. With ``draws`` > 1 the loss is the mean over that
    many independent noise draws: the same expected loss as one draw (the paper's),
    with ``draws`` times less of the variance the noise adds to its gradient. At the
    collapsed start of training that variance is most of the gradient's, so small
    batches learn as if they were larger (docs/results.md).

    Args:
        points_a, points_b: (B, N, 3) keypoints in cameras a and b.
        R_b_a: (B, 3, 3) true rotation of camera a's frame into camera b's.
        noise_std: noise std; 0 disables it (and makes ``draws`` irrelevant).
        generator: random source for the noise (the trainer passes its own so a
            resumed run draws the same noise).
        draws: independent noise draws averaged, at least 1.
    Returns:
        () mean angle in radians over the batch and the draws.
    """
    if draws < 1:
        raise ValueError(f"draws must be at least 1, got {draws}")
    if noise_std > 0:
        noise = torch.randn(
            (draws, 2) + points_a.shape, generator=generator, device=points_a.device, dtype=points_a.dtype
        )  # (D, 2, B, N, 3)
        points_a = (points_a + noise_std * noise[:, 0]).flatten(0, 1)  # (D * B, N, 3)
        points_b = (points_b + noise_std * noise[:, 1]).flatten(0, 1)
        R_b_a = R_b_a.expand((draws,) + R_b_a.shape).flatten(0, 1)
    R_hat = estimate_rotation(points_a, points_b)
    return rotation_angle_loss(R_hat, R_b_a.double()).mean().to(points_a.dtype)


def separation_loss(points: Tensor, delta: float) -> Tensor:
    """Keeps keypoints apart in 3D (paper Sec. 5): hinge on squared distances.

    ``sum_{i != j} max(0, delta - ||x_i - x_j||^2) / (2 N)``, averaged over the batch.
    The normalisation is the reference code's (which also counted the constant
    i = j terms, left out here since they carry no gradient): N / 2 times the paper's
    ``1 / N^2`` form, so a weight here means what the reference code's does. No sqrt, so collapsed
    keypoints have a finite (zero) gradient.

    Args:
        points: (B, N, 3) camera-frame keypoints.
        delta: threshold on the squared distance, object units.
    Returns:
        () scalar.
    """
    N = points.shape[-2]
    d2 = ((points.unsqueeze(-2) - points.unsqueeze(-3)) ** 2).sum(-1)  # (B, N, N)
    off_diag = ~torch.eye(N, dtype=torch.bool, device=points.device)
    hinge = (delta - d2).clamp(min=0.0) * off_diag
    return hinge.sum(dim=(-2, -1)).mean() / (2.0 * N)


def silhouette_loss(prob: Tensor, mask: Tensor) -> Tensor:
    """Probability mass outside the silhouette: mean of ``-log(sum(prob * mask) + 1e-12)``.

    Args:
        prob: (B, N, H, W) spatial distributions; mask: (B, H, W) 0/1 silhouettes.
    Returns:
        () scalar, 0 when all mass lies inside the silhouettes.
    """
    inside = (prob * mask.unsqueeze(1).to(prob.dtype)).sum(dim=(-2, -1))
    return -torch.log(inside + 1e-12).mean()


def variance_loss(prob: Tensor, uv: Tensor) -> Tensor:
    """Spread of each distribution about its mean: mean of ``sum(prob * ||grid - uv||^2)``.

    Args:
        prob: (B, N, H, W); uv: (B, N, 2) pixels (the expectation under ``prob``).
    Returns:
        () scalar in squared [-1, 1] image units.
    """
    H, W = prob.shape[-2:]
    scale = half_size(H, W, like=prob)
    grid = pixel_grid(H, W, dtype=prob.dtype, device=prob.device) / scale  # (H, W, 2)
    d2 = ((grid - (uv / scale)[:, :, None, None, :]) ** 2).sum(-1)  # (B, N, H, W)
    return (prob * d2).sum(dim=(-2, -1)).mean()


def orientation_loss(onet_uv: Tensor, onet_uv_true: Tensor, image_hw: tuple[int, int]) -> Tensor:
    """O-Net loss: mean squared error of the front/back projections.

    Args:
        onet_uv, onet_uv_true: (B, 2, 2) pixels of the points (+1,0,0) and (-1,0,0).
        image_hw: (H, W).
    Returns:
        () mean over all coordinates, squared [-1, 1] image units.
    """
    scale = half_size(*image_hw, like=onet_uv)
    return (((onet_uv - onet_uv_true) / scale) ** 2).mean()


def landmark_loss(uv: Tensor, z: Tensor, landmarks_cam: Tensor, K: Tensor, image_hw: tuple[int, int]) -> Tensor:
    """Supervised baseline: L2 to ground-truth landmarks in image position and depth.

    Keypoint i is trained towards landmark i: its projection (in [-1, 1] image
    units, as the paper's baseline) and its camera depth (object units).

    Args:
        uv: (B, N, 2) pixels; z: (B, N); landmarks_cam: (B, N, 3) camera frame; K: (B, 3, 3).
        image_hw: (H, W).
    Returns:
        () mean over batch and keypoints of ``||duv||^2 + dz^2``.
    """
    if landmarks_cam.shape[-2] != uv.shape[-2]:
        raise ValueError(
            f"supervised training needs one landmark per keypoint: {landmarks_cam.shape[-2]} landmarks, "
            f"{uv.shape[-2]} keypoints"
        )
    scale = half_size(*image_hw, like=uv)
    duv = (uv - project(landmarks_cam, K)) / scale
    dz = z - landmarks_cam[..., 2]
    return ((duv**2).sum(-1) + dz**2).mean()


# ----------------------------------------------------------------------------- combiners


def flag_loss(onet_uv: Tensor, onet_uv_true: Tensor, softness_px: float) -> Tensor:
    """Logistic loss of the orientation flag's margin: ``softplus(-sign(m_true) * m / softness)``.

    ``m = u_front - u_back`` is the O-Net's margin (the flag is ``m > 0``), ``m_true`` the true
    one. A view whose margin has the right sign by several ``softness_px`` costs almost nothing;
    near nose-on or tail-on, where the true margin is small and the L2 loss of the points hardly
    cares about its sign, the loss is about log 2 until the sign is right.

    Args:
        onet_uv, onet_uv_true: (B, 2, 2) pixels of the points (+1,0,0) and (-1,0,0).
        softness_px: margin scale, pixels.
    Returns:
        () mean over the views (a view with a true margin of exactly 0 adds log 2, no gradient).
    """
    margin = onet_uv[:, 0, 0] - onet_uv[:, 1, 0]
    sign = torch.sign(onet_uv_true[:, 0, 0] - onet_uv_true[:, 1, 0])
    return torch.nn.functional.softplus(-sign * margin / softness_px).mean()


def flag_classifier_loss(logit: Tensor, flag: Tensor) -> Tensor:
    """Binary cross-entropy of a classifier O-Net's flag logits.

    Args:
        logit: (B,) scores (flag 1 where > 0); flag: (B,) true 0/1 flags.
    Returns:
        () mean over the views.
    """
    return torch.nn.functional.binary_cross_entropy_with_logits(logit.float(), flag.float())


def orientation_term(
    out_a: dict, out_b: dict, batch: dict, hw: tuple[int, int], flag: float = 0.0, softness_px: float = 2.0
) -> Tensor:
    """O-Net loss of both views of a pair batch (``onet_uv`` outputs against ``onet_uv_a/b``); images (H, W).

    With ``flag`` > 0, plus ``flag`` times the :func:`flag_loss` of both views (``LossConfig.flag``).
    A classifier O-Net (outputs with ``onet_logit``) is trained on the flag alone: the
    :func:`flag_classifier_loss` of both views against ``flag_a/b``.
    """
    if "onet_logit" in out_a:
        return flag_classifier_loss(out_a["onet_logit"], batch["flag_a"]) + flag_classifier_loss(
            out_b["onet_logit"], batch["flag_b"]
        )
    term = orientation_loss(out_a["onet_uv"], batch["onet_uv_a"], hw) + orientation_loss(
        out_b["onet_uv"], batch["onet_uv_b"], hw
    )
    if flag > 0:
        term = term + flag * (
            flag_loss(out_a["onet_uv"], batch["onet_uv_a"], softness_px)
            + flag_loss(out_b["onet_uv"], batch["onet_uv_b"], softness_px)
        )
    return term


def total_loss(
    out_a: dict[str, Tensor],
    out_b: dict[str, Tensor],
    batch: dict[str, Tensor],
    cfg: LossConfig,
    generator: torch.Generator | None = None,
    orientation: bool = True,
) -> tuple[Tensor, dict[str, Tensor]]:
    """The unsupervised objective of the paper with weights from ``cfg``.

    Args:
        out_a, out_b: KeypointNet outputs of the two views (``uv``, ``z``, ``prob``,
            and ``onet_uv`` when the O-Net ran).
        batch: a PairDataset batch (``K_a``, ``K_b``, ``T_b_a``, ``mask_a``, ``mask_b``,
            ``onet_uv_a``, ``onet_uv_b``).
        cfg: weights and constants.
        generator: random source of the pose noise.
        orientation: include the O-Net term (off when the O-Net is frozen or absent).
    Returns:
        (total, parts): the weighted sum and each unweighted term (detached is up to
        the caller), keys ``pose``, ``consistency``, ``separation``, ``silhouette``,
        ``variance``, ``rigidity`` (when its weight is over 0) and ``orientation`` (when included).
    """
    hw = tuple(out_a["prob"].shape[-2:])
    p_a = keypoints_3d(out_a["uv"], out_a["z"], batch["K_a"])
    p_b = keypoints_3d(out_b["uv"], out_b["z"], batch["K_b"])
    parts = {
        "pose": pose_loss(p_a, p_b, batch["T_b_a"][:, :3, :3], cfg.pose_noise, generator, cfg.pose_draws),
        "consistency": consistency_loss(
            out_a["uv"], out_a["z"], out_b["uv"], out_b["z"], batch["K_a"], batch["K_b"], batch["T_b_a"], hw
        ),
        "separation": separation_loss(p_a, cfg.separation_delta) + separation_loss(p_b, cfg.separation_delta),
        "silhouette": silhouette_loss(out_a["prob"], batch["mask_a"]) + silhouette_loss(out_b["prob"], batch["mask_b"]),
        "variance": variance_loss(out_a["prob"], out_a["uv"]) + variance_loss(out_b["prob"], out_b["uv"]),
    }
    if cfg.rigidity > 0:
        parts["rigidity"] = rigidity_loss(p_a, p_b, batch["T_b_a"][:, :3, :3])
    if orientation and "onet_uv" in out_a:
        parts["orientation"] = orientation_term(out_a, out_b, batch, hw, cfg.flag, cfg.flag_softness_px)
    total = sum(getattr(cfg, name) * value for name, value in parts.items())
    return total, parts


def supervised_loss(
    out_a: dict[str, Tensor],
    out_b: dict[str, Tensor],
    batch: dict[str, Tensor],
    cfg: LossConfig,
    orientation: bool = True,
) -> tuple[Tensor, dict[str, Tensor]]:
    """The supervised baseline (paper Table 1 rows a, b): landmark L2 on both views.

    The O-Net, when trained, keeps its own orientation loss (weight ``cfg.orientation``).

    Returns:
        (total, parts) with keys ``landmarks`` (weight ``cfg.landmarks``) and ``orientation``.
    """
    hw = tuple(out_a["prob"].shape[-2:])
    parts = {
        "landmarks": landmark_loss(out_a["uv"], out_a["z"], batch["landmarks_a"], batch["K_a"], hw)
        + landmark_loss(out_b["uv"], out_b["z"], batch["landmarks_b"], batch["K_b"], hw)
    }
    if orientation and "onet_uv" in out_a:
        parts["orientation"] = orientation_term(out_a, out_b, batch, hw, cfg.flag, cfg.flag_softness_px)
    total = sum(getattr(cfg, name) * value for name, value in parts.items())
    return total, parts


__all__ = [
    "consistency_loss",
    "rigidity_loss",
    "pose_loss",
    "estimate_rotation",
    "rotation_angle_loss",
    "separation_loss",
    "silhouette_loss",
    "variance_loss",
    "orientation_loss",
    "flag_loss",
    "flag_classifier_loss",
    "landmark_loss",
    "total_loss",
    "orientation_term",
    "supervised_loss",
]
