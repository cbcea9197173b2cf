"""Global camera model: hand-decoded projections, distortion round trips, field of view, I/O."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from bsr_localization.camera import (
    CAMERA_PARAMS,
    TABLE2_DISTORTION,
    CameraModel,
    CameraSettings,
    load_calibration_yaml,
)
from bsr_model.config import ConfigError

FX, FY, CX, CY, SKEW = 551.746, 550.579, 370.092, 220.353, 0.238
# default placement: optical axis over (1.75, 1.35) m, camera 3.6 m above the pool floor,
# marker plane 0.4 m above it, so the marker plane is DEPTH = 3.2 m from the camera
X0, Y0, DEPTH = 1.75, 1.35, 3.2


def _pinhole(**kw) -> CameraModel:
    return CameraModel(CameraSettings(distortion=(0.0,) * 5, **kw))


def _plumb_bob(x: float, y: float) -> tuple[float, float]:
    """Table 2's plumb_bob model written out (Brown-Conrady, OpenCV's coefficient order)."""
    k1, k2, p1, p2, k3 = 0.103, -1.330, 1.223e-4, -0.002, 3.596
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd


def _pixel(xd: float, yd: float) -> tuple[float, float]:
    """Distorted normalized coordinates through Table 2's K (with its skew) by hand."""
    return FX * xd + SKEW * yd + CX, FY * yd + CY


def test_defaults_are_table2_intrinsics() -> None:
    s = CameraSettings()
    assert (s.fx, s.fy, s.cx, s.cy, s.skew) == (FX, FY, CX, CY, SKEW)
    assert TABLE2_DISTORTION == (0.103, -1.330, 1.223e-4, -0.002, 3.596)
    # the whole of Table 2: K and its full plumb_bob distortion
    assert s.distortion == TABLE2_DISTORTION
    assert (s.image_width, s.image_height) == (740, 500)
    assert s.position_m == (X0, Y0)
    assert (s.height_m, s.marker_height_m) == (3.6, 0.4)
    assert s.height_m - s.marker_height_m == pytest.approx(DEPTH)


def test_hand_decoded_pinhole_projection() -> None:
    # camera over (1.75, 1.35) at 3.6 m, marker plane 0.4 m: depth 3.2 m. A point 0.64 m
    # along +x and 0.32 m along -y of the axis has normalized (0.64/3.2, 0.32/3.2) = (0.2, 0.1)
    # (image v grows towards -y), so u = 551.746*0.2 + 0.238*0.1 + 370.092 = 480.4650 and
    # v = 550.579*0.1 + 220.353 = 275.4109.
    cam = _pinhole()
    px = cam.project([1.75 + 0.64, 1.35 - 0.32, 0.4])
    np.testing.assert_allclose(px, [[480.4650, 275.4109]], atol=1e-9)
    np.testing.assert_allclose(cam.pixel_to_pool(px), [[2.39, 1.03]], atol=1e-12)
    # the optical axis' foot point lands on the principal point, at any height
    np.testing.assert_allclose(cam.project([[X0, Y0, 0.0], [X0, Y0, 1.0]]),
                               [[CX, CY], [CX, CY]], atol=1e-9)


def test_hand_decoded_camera_yaw() -> None:
    # yaw 90 deg: image u runs along pool +y, image v along pool +x
    cam = _pinhole(yaw_rad=math.pi / 2)
    px = cam.project([X0 + 0.32, Y0 + 0.64, 0.4])
    np.testing.assert_allclose(px, [[FX * 0.2 + SKEW * 0.1 + CX, FY * 0.1 + CY]], atol=1e-9)


def test_hand_decoded_table2_distortion() -> None:
    # the default camera is Table 2's: ideal normalized points on the marker plane (depth
    # 3.2 m) through the plumb_bob formula and K written out above
    k1, k2, p1, p2, k3 = TABLE2_DISTORTION
    x, y = 0.5, 0.0  # on the u axis only k1, k2, k3 and p2 act
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3  # 0.9988125
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)  # 0.49790625
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y  # 3.0575e-5
    assert radial == pytest.approx(0.9988125)
    assert (xd, yd) == pytest.approx(_plumb_bob(x, y), abs=1e-15)
    cam = CameraModel()
    px = cam.project([X0 + 0.5 * DEPTH, Y0 - 0.0, 0.4])
    np.testing.assert_allclose(px, [[FX * xd + SKEW * yd + CX, FY * yd + CY]], atol=1e-9)
    # off both axes every term acts: normalized (0.4, 0.25) is 1.28 m along +x and 0.8 m
    # along -y of the axis -> pixel (589.5328, 357.3446)
    xd, yd = _plumb_bob(0.4, 0.25)
    px = cam.project([X0 + 0.4 * DEPTH, Y0 - 0.25 * DEPTH, 0.4])
    np.testing.assert_allclose(px, [_pixel(xd, yd)], atol=1e-9)
    np.testing.assert_allclose(px, [[589.5328, 357.3446]], atol=1e-4)
    np.testing.assert_allclose(cam.pixel_to_pool(px), [[X0 + 1.28, Y0 - 0.8]], atol=1e-9)
    # the pool's far corners on the marker plane, normalized radius 0.65 and 0.70: Table 2
    # stretches them outward by 8 % and 14 %, and they still land inside the 740 x 500 image
    # (0, 2.5): normalized (-1.75/3.2, -1.15/3.2) -> pixel (42.235, 5.759)
    # (3.5, 0): normalized (1.75/3.2, 1.35/3.2) -> pixel (712.083, 483.966)
    corners = [(0.0, 2.5), (3.5, 0.0)]
    px = cam.project([[cx, cy, 0.4] for cx, cy in corners])
    hand = [_pixel(*_plumb_bob((cx - X0) / DEPTH, (Y0 - cy) / DEPTH)) for cx, cy in corners]
    np.testing.assert_allclose(px, hand, atol=1e-9)
    np.testing.assert_allclose(px, [[42.235, 5.759], [712.083, 483.966]], atol=1e-3)
    np.testing.assert_allclose(cam.pixel_to_pool(px), corners, atol=1e-9)


@pytest.mark.parametrize("table2", [False, True])
def test_pixel_to_pool_inverts_project_over_the_image(table2: bool) -> None:
    # the default (Table 2's full polynomial, on the image it was calibrated for) and a pinhole
    s = CameraSettings() if table2 else CameraSettings(distortion=(0.0,) * 5)
    cam = CameraModel(s)
    u, v = np.meshgrid(np.linspace(0, s.image_width - 1, 41), np.linspace(0, s.image_height - 1,
                                                                           31))
    px = np.column_stack([u.ravel(), v.ravel()])
    for z in (0.0, 0.4, 1.0):
        xy = cam.pixel_to_pool(px, z)
        assert np.all(np.isfinite(xy))
        back = cam.project(np.column_stack([xy, np.full(len(xy), z)]))
        np.testing.assert_allclose(back, px, atol=1e-6)


def test_tabulated_whole_pixels_equal_the_solve_and_invert_opencvs_projection() -> None:
    """After tabulate_pixels, whole pixels are looked up: the same rays as the iterative
    solve (to 1e-12), and projected back by the forward model (checked against hand-decoded
    pixels and OpenCV above) to within 1e-8 px; fractional pixels, pixels outside the image
    and non-finite input take the old path unchanged."""
    cam = CameraModel()
    exact = CameraModel()
    cam.tabulate_pixels()
    rng = np.random.default_rng(5)
    w, h = cam.width, cam.height
    whole = np.vstack([rng.integers(0, [w, h], size=(400, 2)),
                       [[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]]]).astype(float)
    for z in (0.0, 0.4, 1.0):
        got = cam.pixel_to_pool(whole, z)
        np.testing.assert_allclose(got, exact.pixel_to_pool(whole, z), rtol=0, atol=1e-12)
        back = exact.project(np.column_stack([got, np.full(len(got), z)]))
        np.testing.assert_allclose(back, whole, rtol=0, atol=1e-8)
    np.testing.assert_allclose(cam.undistort_normalized(whole), exact.undistort_normalized(whole),
                               rtol=0, atol=1e-13)
    others = np.vstack([whole[:50] + 0.25, [[-1.0, 3.0], [w, 3.0], [3.0, h]]])
    np.testing.assert_array_equal(cam.pixel_to_pool(others), exact.pixel_to_pool(others))
    # integer pixels (contours as OpenCV gives them) are the same whole pixels
    for dtype in (np.int32, np.int64, np.uint16):
        ints = whole.astype(dtype)
        np.testing.assert_array_equal(cam.pixel_to_pool(ints), cam.pixel_to_pool(whole))
        np.testing.assert_allclose(cam.pixel_to_pool(ints), exact.pixel_to_pool(whole),
                                   rtol=0, atol=1e-12)
    outside = np.array([[-1, 3], [w, 3], [3, h], [5, 5]], dtype=np.int32)
    np.testing.assert_array_equal(cam.pixel_to_pool(outside),
                                  exact.pixel_to_pool(outside.astype(float)))
    with pytest.raises(ValueError, match="finite"):
        cam.pixel_to_pool([[np.nan, 3.0]])


def test_undistortion_needs_more_than_opencv_default_iterations() -> None:
    # OpenCV's default criteria stop after 5 iterations; near Table 2's field corners that is
    # visibly wrong, which is why the model iterates to convergence.
    cam = CameraModel()  # Table 2's polynomial
    corner = np.array([[0.0, 0.0]])
    k_no_skew = np.array([[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]])
    # skew moves the corner by 0.238 * 0.4 px; undo it before calling OpenCV (which ignores it)
    shifted = corner - [[SKEW * (-CY / FY), 0.0]]
    default = cv2.undistortPoints(shifted.reshape(1, 1, 2), k_no_skew,
                                  np.array(TABLE2_DISTORTION)).reshape(2)
    good = cam.undistort_normalized(corner)[0]
    assert np.linalg.norm(default - good) > 1e-3
    np.testing.assert_allclose(cam.distort_normalized(good[None]),
                               [[(0 - CX - SKEW * (-CY / FY)) / FX, -CY / FY]], atol=1e-12)


def test_project_agrees_with_numpy_distortion_model() -> None:
    cam = CameraModel()
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.7, 0.7, (200, 2))
    pts = cam.center + np.column_stack([xy * DEPTH, np.full(200, DEPTH)]) @ cam.R_wc.T
    d = cam.distort_normalized(xy)
    expected = np.column_stack([FX * d[:, 0] + SKEW * d[:, 1] + CX, FY * d[:, 1] + CY])
    np.testing.assert_allclose(cam.project(pts), expected, atol=1e-6)


@pytest.mark.parametrize("yaw", [0.0, 0.7])
def test_project_point_equals_opencv_projection(yaw: float) -> None:
    """The one-point projection of the search window against cv2.projectPoints (through
    project) with Table 2's distortion, and the hand-decoded pinhole point."""
    cam = CameraModel(CameraSettings(yaw_rad=yaw))
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(0.0, 3.5, 300), rng.uniform(0.0, 2.5, 300),
                           rng.uniform(0.0, 0.6, 300)])
    got = np.array([cam.project_point(*p) for p in pts])
    np.testing.assert_allclose(got, cam.project(pts), rtol=0, atol=1e-9)
    assert cam.project_point(*_pinhole().center[:2], 0.4) == pytest.approx((CX, CY))
    assert _pinhole().project_point(1.75 + 0.64, 1.35 - 0.32, 0.4) == pytest.approx(
        (480.4650, 275.4109), abs=1e-4)
    assert all(math.isnan(v) for v in cam.project_point(1.0, 1.0, 4.0))  # behind it


def test_whole_pool_in_view_at_the_marker_plane() -> None:
    cam = CameraModel()
    # default marker plane, 0.4 m: the corner (0, 2.5) lands at v = 5.76 (hand-decoded above)
    assert cam.pool_in_view(margin_px=5)
    assert not cam.pool_in_view(margin_px=6)
    assert cam.pool_in_view(0.0, margin_px=30)  # floor
    assert not cam.pool_in_view(0.5)  # closer to the camera the pool outgrows the image
    assert cam.ground_sample_distance() == pytest.approx(DEPTH / FX)  # 5.8 mm/px
    # pinhole by hand: the edge y = 2.5 m, 1.15 m beyond the axis, reaches v = 0 at the depth
    # 1.15 * fy / cy = 2.8735 m, i.e. z = 0.7265 m; the other edges leave later (x = 0 at
    # depth 1.75 fx / cx = 2.609 m, x = 3.5 at 1.75 fx / (739 - cx) = 2.617 m, y = 0 at
    # 1.35 fy / (499 - cy) = 2.667 m)
    pin = _pinhole()
    assert pin.pool_in_view(0.72)
    assert not pin.pool_in_view(0.733)


def test_points_behind_the_camera_are_nan() -> None:
    cam = CameraModel()
    px = cam.project([[1.0, 1.0, 4.0], [1.0, 1.0, 0.4]])  # camera at 3.6 m
    assert np.all(np.isnan(px[0])) and np.all(np.isfinite(px[1]))
    with pytest.raises(ValueError, match="below the camera"):
        cam.pixel_to_pool([[10.0, 10.0]], plane_z=3.7)
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        cam.project([[1.0, 2.0]])


def test_non_monotone_distortion_over_the_image_is_refused() -> None:
    # barrel k1 = -0.5 folds back at r = 0.816 (r_d = 0.544), inside the default 740 x 500
    # image (its corner (739, 499) is at r_d = hypot(368.9/fx, 278.6/fy) = 0.84)
    with pytest.raises(ConfigError, match="camera.distortion.*cannot be inverted"):
        CameraSettings(distortion=(-0.5, 0.0, 0.0, 0.0, 0.0))
    # the same lens is fine on a small image that stays inside r_d < 0.54
    CameraSettings(distortion=(-0.5, 0.0, 0.0, 0.0, 0.0), image_width=500, image_height=300,
                   cx=250.0, cy=150.0)


def test_settings_validation_names_the_key() -> None:
    with pytest.raises(ConfigError, match="camera.marker_height_m"):
        CameraSettings(marker_height_m=3.6)  # the camera's own height
    with pytest.raises(ConfigError, match="camera.marker_height_m"):
        CameraSettings(marker_height_m=3.56)  # less than 5 cm below it
    with pytest.raises(ConfigError, match="camera.distortion"):
        CameraSettings.from_flat({"camera.distortion": [0.1, 0.2]})
    with pytest.raises(ConfigError, match="unknown parameter 'camera.fxx'"):
        CameraSettings.from_flat({"camera.fxx": 1.0})
    with pytest.raises(ConfigError, match="camera.image_width"):
        CameraSettings.from_flat({"camera.image_width": 640.5})
    assert {p.name for p in CAMERA_PARAMS} == set(CameraSettings().to_flat())


def test_camera_info_round_trip() -> None:
    cam = CameraModel()
    info = cam.to_camera_info()
    assert info["distortion_model"] == "plumb_bob"
    assert (info["width"], info["height"]) == (740, 500)
    assert info["k"] == [FX, SKEW, CX, 0.0, FY, CY, 0.0, 0.0, 1.0]
    assert info["p"] == [FX, SKEW, CX, 0.0, 0.0, FY, CY, 0.0, 0.0, 0.0, 1.0, 0.0]
    assert info["r"] == [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]
    assert info["d"] == [0.103, -1.330, 1.223e-4, -0.002, 3.596]
    other = CameraSettings(position_m=(1.0, 1.0))
    back = CameraSettings.from_camera_info(info, base=other)
    assert back == other.replace(distortion=tuple(info["d"]))
    with pytest.raises(ConfigError, match="plumb_bob"):
        CameraSettings.from_camera_info({**info, "distortion_model": "equidistant"})
    with pytest.raises(ConfigError, match="lacks field 'k'"):
        CameraSettings.from_camera_info({"distortion_model": "plumb_bob"})


def test_calibration_yaml(tmp_path: Path) -> None:
    path = tmp_path / "camera.yaml"
    path.write_text(
        "image_width: 800\nimage_height: 600\ncamera_name: global\n"
        "camera_matrix: {rows: 3, cols: 3, data: [600.0, 0.0, 400.0, 0.0, 601.0, 300.0, 0, 0, 1]}\n"
        "distortion_model: plumb_bob\n"
        "distortion_coefficients: {rows: 1, cols: 5, data: [0.01, -0.02, 0.0, 0.0, 0.0]}\n"
        "rectification_matrix: {rows: 3, cols: 3, data: [1, 0, 0, 0, 1, 0, 0, 0, 1]}\n"
    )
    s = CameraSettings.from_calibration_yaml(path, base=CameraSettings(height_m=3.0))
    assert (s.fx, s.fy, s.cx, s.cy, s.skew) == (600.0, 601.0, 400.0, 300.0, 0.0)
    assert (s.image_width, s.image_height, s.height_m) == (800, 600, 3.0)
    assert s.distortion == (0.01, -0.02, 0.0, 0.0, 0.0)
    bad = tmp_path / "bad.yaml"
    bad.write_text("image_width: 800\nimage_height: 600\n")
    with pytest.raises(ConfigError, match="lacks 'camera_matrix'"):
        load_calibration_yaml(bad)
    with pytest.raises(ConfigError, match="does not exist"):
        load_calibration_yaml(tmp_path / "missing.yaml")


def test_ros_parameter_file(tmp_path: Path) -> None:
    path = tmp_path / "params.yaml"
    path.write_text("/**:\n  ros__parameters:\n    camera:\n      height_m: 2.8\n"
                    "localizer:\n  ros__parameters:\n    camera:\n      position_m: [1.5, 1.5]\n")
    s = CameraSettings.from_yaml(path, "localizer")
    assert s.height_m == 2.8 and s.position_m == (1.5, 1.5)
