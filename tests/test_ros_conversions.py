"""kpn_ros.conversions against numpy / OpenCV / SciPy oracles (no DDS, fast)."""

from __future__ import annotations

import array

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2, PointField
from std_msgs.msg import Header
from visualization_msgs.msg import Marker

from kpn_core.viz import keypoint_colors
from kpn_ros import conversions as cv
from kpn_ros import diagnostics as dg
from kpn_ros import markers as mk
from kpn_ros.testing import make_test_image

RNG = np.random.default_rng(0)
RGB = RNG.integers(0, 256, size=(5, 7, 3), dtype=np.uint8)
GREY = np.round(RGB.astype(np.float64).mean(axis=2)).astype(np.uint8)


def header(sec=12, nsec=345, frame="cam_optical") -> Header:
    h = Header(frame_id=frame)
    h.stamp.sec, h.stamp.nanosec = sec, nsec
    return h


def raw_image(encoding: str, pixels: np.ndarray, step: int, bigendian: bool = False) -> Image:
    """An Image built row by row from (H, W, C) pixels (independent of make_test_image)."""
    H, W = pixels.shape[:2]
    rows = pixels.reshape(H, -1).view(np.uint8)
    data = bytearray()
    for r in rows:
        b = r.tobytes()
        data += b + b"\xee" * (step - len(b))
    msg = Image(height=H, width=W, encoding=encoding, is_bigendian=bigendian, step=step)
    msg.data = array.array("B", bytes(data))
    return msg


# ----------------------------------------------------------------------------- Image -> RGB


@pytest.mark.parametrize("padding", [0, 3])
@pytest.mark.parametrize(
    "encoding, pixels, expected",
    [
        ("rgb8", RGB, RGB),
        ("bgr8", RGB[..., ::-1], RGB),
        ("rgba8", np.concatenate([RGB, np.full((5, 7, 1), 9, np.uint8)], axis=2), RGB),
        ("bgra8", np.concatenate([RGB[..., ::-1], np.full((5, 7, 1), 9, np.uint8)], axis=2), RGB),
        ("mono8", GREY[..., None], np.repeat(GREY[..., None], 3, axis=2)),
    ],
)
def test_image_to_rgb_8bit_encodings_with_row_padding(encoding, pixels, expected, padding):
    pixels = np.ascontiguousarray(pixels)
    msg = raw_image(encoding, pixels, step=pixels.shape[1] * pixels.shape[2] + padding)
    out = cv.image_to_rgb(msg)
    assert out.shape == (5, 7, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(out, expected)


@pytest.mark.parametrize("bigendian", [False, True])
def test_image_to_rgb_mono16_honours_endianness(bigendian):
    values = RNG.integers(0, 65536, size=(4, 6), dtype=np.uint16)
    wire = values.astype(">u2" if bigendian else "<u2")
    msg = raw_image("mono16", wire[..., None], step=12 + 2, bigendian=bigendian)
    out = cv.image_to_rgb(msg)
    expected = (values // 256).astype(np.uint8)
    for c in range(3):
        np.testing.assert_array_equal(out[..., c], expected)


def test_image_to_rgb_is_zero_copy_for_rgb8():
    msg = raw_image("rgb8", RGB, step=7 * 3 + 5)
    out = cv.image_to_rgb(msg)
    assert np.shares_memory(out, np.frombuffer(msg.data, np.uint8))
    np.testing.assert_array_equal(out, RGB)


@pytest.mark.parametrize("encoding", list(cv.IMAGE_ENCODINGS))
@pytest.mark.parametrize("bigendian", [False, True])
def test_make_test_image_round_trips(encoding, bigendian):
    msg = make_test_image(RGB, encoding, header(), padding=2, bigendian=bigendian)
    out = cv.image_to_rgb(msg)
    expected = RGB if cv.IMAGE_ENCODINGS[encoding][2] is not None else np.repeat(GREY[..., None], 3, axis=2)
    np.testing.assert_array_equal(out, expected)


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(encoding="yuv422"), "unsupported image encoding 'yuv422'"),
        (dict(encoding="RGB8"), "unsupported image encoding 'RGB8'"),
        (dict(height=0), "zero-sized image"),
        (dict(width=0, step=0), "zero-sized image"),
        (dict(step=20), "step 20 is shorter than a row"),
        (
            dict(data=array.array("B", bytes(5 * 21 - 1))),
            "data has 104 bytes, expected step \\* height = 21 \\* 5 = 105",
        ),
        (dict(data=array.array("B")), "data has 0 bytes"),
        (dict(height=6), "expected step \\* height = 21 \\* 6"),
    ],
)
def test_image_to_rgb_rejects_bad_messages(change, match):
    msg = raw_image("rgb8", RGB, step=21)
    for k, v in change.items():
        setattr(msg, k, v)
    with pytest.raises(ValueError, match=match):
        cv.image_to_rgb(msg)


# ----------------------------------------------------------------------------- compressed


@pytest.mark.parametrize("ext", [".png", ".jpg"])
def test_compressed_image_to_rgb_matches_opencv(ext):
    ok, enc = cv2.imencode(ext, cv2.cvtColor(RGB, cv2.COLOR_RGB2BGR))
    assert ok
    msg = CompressedImage(format=ext[1:])
    msg.data = array.array("B", enc.tobytes())
    out = cv.compressed_image_to_rgb(msg)
    expected = cv2.cvtColor(cv2.imdecode(enc, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(out, expected)
    if ext == ".png":  # lossless: exactly the input
        np.testing.assert_array_equal(out, RGB)


@pytest.mark.parametrize(
    "fmt, data, match",
    [
        ("jpeg", b"", "has no data"),
        ("jpeg", b"\xff\xd8 definitely not a jpeg", "undecodable compressed image \\(format 'jpeg', 24 bytes\\)"),
        ("16UC1; compressedDepth", b"\x00" * 16, "compressed depth images are not supported"),
    ],
)
def test_compressed_image_to_rgb_rejects_bad_data(fmt, data, match):
    msg = CompressedImage(format=fmt)
    msg.data = array.array("B", data)
    with pytest.raises(ValueError, match=match):
        cv.compressed_image_to_rgb(msg)


# ----------------------------------------------------------------------------- CameraInfo


def camera_info(K, width=640, height=480, P=None) -> CameraInfo:
    msg = CameraInfo(width=width, height=height)
    msg.k = np.asarray(K, np.float64).ravel()
    if P is not None:
        msg.p = np.asarray(P, np.float64).ravel()
    return msg


K_CAM = np.array([[500.0, 0.0, 319.5], [0.0, 510.0, 239.5], [0.0, 0.0, 1.0]])


def test_camera_info_to_K_plain_and_projection_matrix():
    np.testing.assert_array_equal(cv.camera_info_to_K(camera_info(K_CAM)), K_CAM)
    P = np.hstack([K_CAM * [[0.9], [0.9], [1.0]], [[10.0], [0.0], [0.0]]])
    np.testing.assert_array_equal(cv.camera_info_to_K(camera_info(K_CAM, P=P), matrix="p"), P[:, :3])


def test_camera_info_binning_and_roi_follow_the_pixel_centre_convention():
    msg = camera_info(K_CAM)
    msg.roi.x_offset, msg.roi.y_offset, msg.roi.width, msg.roi.height = 100, 40, 320, 240
    msg.binning_x = msg.binning_y = 2
    K = cv.camera_info_to_K(msg)
    # A 3D point's pixel in the full image, mapped by ROI then 2x2 binning (pixel centres).
    X = np.array([0.3, -0.2, 2.0])
    u_full = K_CAM @ X / X[2]
    u_roi = u_full[:2] - [100, 40]
    u_bin = (u_roi + 0.5) / 2 - 0.5
    np.testing.assert_allclose((K @ X / X[2])[:2], u_bin, atol=1e-12)
    assert cv.camera_info_size(msg) == (160, 120)


@pytest.mark.parametrize(
    "K, match",
    [
        (np.zeros((3, 3)), "K\\[0\\] == 0: the camera is not calibrated"),
        ([[500, 0, 320], [0, 0, 240], [0, 0, 1]], "not a pinhole matrix"),
        ([[500, 0, 320], [0, 500, 240], [0, 0, 0]], "not a pinhole matrix"),
        ([[500, 0, np.nan], [0, 500, 240], [0, 0, 1]], "not a pinhole matrix"),
    ],
)
def test_camera_info_to_K_rejects_uncalibrated(K, match):
    with pytest.raises(ValueError, match=match):
        cv.camera_info_to_K(camera_info(K))


# ----------------------------------------------------------------------------- Image out


def test_rgb_to_image_round_trip_and_header():
    h = header(3, 4, "x")
    msg = cv.rgb_to_image(RGB, h)
    assert (msg.encoding, msg.step, msg.height, msg.width, msg.is_bigendian) == ("rgb8", 21, 5, 7, False)
    assert cv.header_key(msg.header) == (3, 4, "x")
    np.testing.assert_array_equal(cv.image_to_rgb(msg), RGB)
    grey = cv.rgb_to_image(GREY, h)
    assert grey.encoding == "mono8"
    np.testing.assert_array_equal(cv.image_to_rgb(grey)[..., 1], GREY)
    with pytest.raises(ValueError, match="uint8 array, got float32"):
        cv.rgb_to_image(RGB.astype(np.float32), h)


# ----------------------------------------------------------------------------- PointCloud2


def test_keypoints_pointcloud2_layout_and_round_trip():
    pts = RNG.normal(size=(10, 3)).astype(np.float64) + [0, 0, 7]
    uv = RNG.uniform(0, 640, size=(10, 2))
    msg = cv.keypoints_to_pointcloud2(pts, uv, header(1, 2, "cam"), confidence=0.75)
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (1, 10, 28, 280)
    assert msg.is_bigendian is False and msg.is_dense is True
    layout = [(f.name, f.offset, f.datatype, f.count) for f in msg.fields]
    F, U = PointField.FLOAT32, PointField.UINT32
    assert layout == [
        ("x", 0, F, 1),
        ("y", 4, F, 1),
        ("z", 8, F, 1),
        ("u", 12, F, 1),
        ("v", 16, F, 1),
        ("id", 20, U, 1),
        ("confidence", 24, F, 1),
    ]
    # Parse the bytes with an independently written numpy dtype.
    oracle = np.dtype(
        {
            "names": ["x", "y", "z", "u", "v", "id", "confidence"],
            "formats": ["<f4"] * 5 + ["<u4", "<f4"],
            "offsets": [0, 4, 8, 12, 16, 20, 24],
            "itemsize": 28,
        }
    )
    rec = np.frombuffer(bytes(msg.data), dtype=oracle)
    np.testing.assert_array_equal(rec["confidence"], np.float32(0.75))
    # an unknown confidence (NaN) does not make the points non-dense
    assert cv.keypoints_to_pointcloud2(pts, uv, header()).is_dense is True
    np.testing.assert_array_equal(np.stack([rec["x"], rec["y"], rec["z"]], 1), pts.astype(np.float32))
    np.testing.assert_array_equal(np.stack([rec["u"], rec["v"]], 1), uv.astype(np.float32))
    np.testing.assert_array_equal(rec["id"], np.arange(10))
    back = cv.pointcloud2_to_structured(msg)
    np.testing.assert_array_equal(back["z"], pts[:, 2].astype(np.float32))


def test_pointcloud2_is_dense_false_with_nan_and_empty_cloud():
    pts = np.array([[0.0, 0.0, 1.0], [np.nan, 0.0, 1.0]])
    msg = cv.keypoints_to_pointcloud2(pts, np.zeros((2, 2)), header())
    assert msg.is_dense is False
    empty = cv.keypoints_to_pointcloud2(np.zeros((0, 3)), np.zeros((0, 2)), header())
    assert (empty.width, empty.row_step, len(empty.data)) == (0, 0, 0)
    assert len(cv.pointcloud2_to_structured(empty)) == 0


def test_pointcloud2_to_structured_big_endian_and_row_padding():
    # 2 rows x 3 points of (float64 a at offset 8, int16 b at 0), point_step 18, row_step 60.
    a = RNG.normal(size=(2, 3))
    b = RNG.integers(-1000, 1000, size=(2, 3)).astype(np.int16)
    data = bytearray()
    for r in range(2):
        for c in range(3):
            data += np.array(b[r, c], ">i2").tobytes() + b"\x00" * 6 + np.array(a[r, c], ">f8").tobytes() + b"\x00\x00"
        data += b"\x7f" * (60 - 3 * 18)
    msg = PointCloud2(height=2, width=3, point_step=18, row_step=60, is_bigendian=True)
    msg.fields = [
        PointField(name="b", offset=0, datatype=PointField.INT16, count=1),
        PointField(name="a", offset=8, datatype=PointField.FLOAT64, count=1),
    ]
    msg.data = array.array("B", bytes(data))
    rec = cv.pointcloud2_to_structured(msg)
    np.testing.assert_array_equal(rec["a"], a.ravel())
    np.testing.assert_array_equal(rec["b"], b.ravel())
    msg.data = array.array("B", bytes(data[:-1]))
    with pytest.raises(ValueError, match="expected row_step \\* height = 120"):
        cv.pointcloud2_to_structured(msg)


def test_keypoints_to_pointcloud2_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="points \\(N, 3\\) and uv \\(N, 2\\), got \\(3, 3\\) and \\(2, 2\\)"):
        cv.keypoints_to_pointcloud2(np.zeros((3, 3)), np.zeros((2, 2)), header())


# ----------------------------------------------------------------------------- poses


def test_rotation_matrix_to_quaternion_round_trips_with_w_non_negative():
    rots = [Rotation.random(random_state=s) for s in range(200)]
    # The hard cases of any matrix-to-quaternion method: identity, 180 degrees about each axis, near-180.
    rots += [Rotation.identity()] + [Rotation.from_rotvec(np.pi * e) for e in np.eye(3)]
    rots += [Rotation.from_rotvec((np.pi - 1e-7) * np.array([1.0, 1.0, 0.0]) / np.sqrt(2))]
    for r in rots:
        q = cv.rotation_matrix_to_quaternion(r.as_matrix())
        ref = r.as_quat()  # (x, y, z, w)
        ref = -ref if ref[3] < 0 else ref
        assert q[3] >= 0
        # q and -q are the same rotation; at w == 0 either sign is valid.
        assert min(np.abs(q - ref).max(), np.abs(q + ref).max()) < 1e-9
        np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), r.as_matrix(), atol=1e-9)


@pytest.mark.parametrize(
    "R, match", [(np.diag([1.0, 1.0, -1.0]), "det = -1"), (2 * np.eye(3), "not a rotation"), (np.eye(2), "finite 3x3")]
)
def test_rotation_matrix_to_quaternion_rejects_non_rotations(R, match):
    with pytest.raises(ValueError, match=match):
        cv.rotation_matrix_to_quaternion(R)


def test_pose_to_msg():
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [0.1, -0.7, 2.0]).as_matrix()
    T[:3, 3] = [0.5, -1.0, 3.0]
    A = RNG.normal(size=(6, 6))
    C = A @ A.T
    msg = cv.pose_to_msg(T, C, header(7, 8, "cam"))
    p = msg.pose.pose
    assert cv.header_key(msg.header) == (7, 8, "cam")
    np.testing.assert_allclose([p.position.x, p.position.y, p.position.z], T[:3, 3])
    q = [p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]
    np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), T[:3, :3], atol=1e-12)
    np.testing.assert_allclose(np.asarray(msg.pose.covariance).reshape(6, 6), C)
    with pytest.raises(ValueError, match="symmetric 6x6"):
        cv.pose_to_msg(T, A, header())
    bad = T.copy()
    bad[3, 0] = 1.0
    with pytest.raises(ValueError, match="4x4 rigid transform"):
        cv.pose_to_msg(bad, C, header())


def test_object_axes_markers_point_along_the_rotation_columns():
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [0.3, -0.2, 1.0]).as_matrix()
    T[:3, 3] = [0.1, -0.2, 5.0]
    arrows = mk.object_axes_markers(T, header(1, 1, "cam"), length=2.0)
    assert [m.id for m in arrows] == [0, 1, 2] and all(m.type == Marker.ARROW for m in arrows)
    for i, m in enumerate(arrows):
        a, b = (np.array([p.x, p.y, p.z]) for p in m.points)
        np.testing.assert_allclose(a, T[:3, 3])
        np.testing.assert_allclose(b - a, 2.0 * T[:3, i], atol=1e-12)
        assert [m.color.r, m.color.g, m.color.b][i] == 1.0


# ----------------------------------------------------------------------------- markers, diagnostics


def test_frame_markers_show_keypoints_only_when_confident():
    pts = np.array([[0.0, 0.0, 7.0], [1.0, 0.0, 7.0], [0.0, 1.0, 8.0]])
    T = np.eye(4)
    T[:3, 3] = [0.3, 0.3, 7.3]
    sure = mk.frame_markers(pts, header(1, 1, "cam"), 0.9, 0.5, object_T=T, axes_length=1.0)
    kinds = [(m.ns, m.type, m.action) for m in sure.markers]
    assert kinds[0][2] == Marker.DELETEALL and sum(k[1] == Marker.SPHERE for k in kinds) == 3
    assert [k[1] for k in kinds if k[0] == "kpn/object"] == [Marker.ARROW] * 3 and sure.markers[-1].text == "0.90"
    unsure = mk.frame_markers(pts, header(1, 1, "cam"), 0.2, 0.5)
    assert [m.action for m in unsure.markers] == [Marker.DELETEALL, Marker.ADD]  # a clear, then the text
    assert unsure.markers[-1].text == "0.20 < 0.50"
    text = unsure.markers[-1].pose.position
    assert text.y < pts[:, 1].mean()  # above the keypoints: -y is up in the optical frame


def test_markers_delete_all_first_then_coloured_spheres():
    pts = np.array([[0.0, 0.0, 7.0], [1.0, 0.0, 7.0], [np.nan, 0.0, 7.0], [0.0, 1.0, 8.0]])
    arr = mk.keypoints_to_markers(pts, header(1, 1, "cam"))
    assert arr.markers[0].action == Marker.DELETEALL
    spheres = [m for m in arr.markers if m.type == Marker.SPHERE]
    assert [m.id for m in spheres] == [0, 1, 3]  # the NaN keypoint is not drawn (and was cleared)
    colors = keypoint_colors(4) / 255.0
    for m in spheres:
        assert m.header.frame_id == "cam" and m.action == Marker.ADD
        np.testing.assert_allclose([m.color.r, m.color.g, m.color.b], colors[m.id], atol=1e-7)
        assert (
            m.color.a == 1.0 and 0 <= min(m.color.r, m.color.g, m.color.b) <= max(m.color.r, m.color.g, m.color.b) <= 1
        )
        np.testing.assert_allclose([m.pose.position.x, m.pose.position.y, m.pose.position.z], pts[m.id])
        assert m.scale.x == pytest.approx(0.03 * 7.0)
    labels = [m for m in arr.markers if m.type == Marker.TEXT_VIEW_FACING]
    assert [m.text for m in labels] == ["0", "1", "3"]


def test_diagnostics_msg():
    msg = dg.diagnostics_msg("kpn: keypoints", "cpu", "warn", "2 rejected", {"rate": 29.97123, "dropped": 3}, header())
    assert msg.status[0].level == b"\x01" and msg.status[0].name == "kpn: keypoints"
    assert dg.diagnostic_values(msg) == {"rate": "29.97", "dropped": "3"}
    with pytest.raises(ValueError, match="diagnostic level must be one of"):
        dg.diagnostics_msg("n", "h", "bad", "", {}, header())
