"""Camera calibration (``bsr-camera-calibrate``) against known cameras.

Intrinsics: checkerboard views are rendered exactly through a known ``K`` and ``plumb_bob``
distortion -- every (2x2 supersampled) pixel's ray is undistorted with OpenCV and intersected
with the board plane, whose square colour it takes -- then calibrated with the tool and
compared with the truth. The 2x2 supersampling leaves a small bias (fx, fy about 0.1 % high,
cx, cy 0.4 px low with these 12 views; 4x4 supersampling brings fx within 0.02 %), well inside
the 1 % asked for; it is kept for speed.

Pool pose: the pool's floor corners are projected through a known placement (straight down, or
tilted with ``cv2.projectPoints``) and solved back.
"""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from bsr_localization.calibrate import (
    CalibrationError,
    _project_full,
    calibrate_intrinsics,
    calibration_yaml_text,
    main,
    pool_corner_points,
    solve_pool_pose,
    write_calibration_yaml,
)
from bsr_localization.camera import CameraModel, CameraSettings, load_calibration_yaml

pytestmark = pytest.mark.timeout(60)

W, H = 740, 500
K_TRUE = np.array([[551.7, 0.0, 370.1], [0.0, 550.6, 220.4], [0.0, 0.0, 1.0]])
D_TRUE = np.array([-0.28, 0.09, 0.0008, -0.0012, 0.0])  # barrel, tangential of both signs
PATTERN, SQUARE_M, SS = (9, 6), 0.03, 2
# board centre positions in normalized image coordinates (the image spans x in [-0.67, 0.67],
# y in [-0.40, 0.51] with this K): corners, edges and centre of the field
_SPOTS = [(-0.36, -0.12), (0.36, -0.12), (-0.36, 0.26), (0.36, 0.26), (0.0, 0.06),
          (0.0, -0.13), (0.0, 0.27), (-0.4, 0.07), (0.4, 0.07), (-0.2, 0.15), (0.2, -0.05),
          (0.2, 0.2)]


def _rays(K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Ideal normalized ray (x, y) of every supersample of a W x H image, shape (H*SS, W*SS, 2)."""
    u = (np.arange(W * SS) + 0.5) / SS - 0.5
    v = (np.arange(H * SS) + 0.5) / SS - 0.5
    uu, vv = np.meshgrid(u, v)
    pts = np.column_stack([uu.ravel(), vv.ravel()]).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
    return cv2.undistortPoints(pts, K, D, None, None, None, crit).reshape(H * SS, W * SS, 2)


def _render_board(rays: np.ndarray, rvec: np.ndarray, tvec: np.ndarray,
                  rng: np.random.Generator) -> np.ndarray:
    """mono8 view of the board at pose (rvec, tvec): p_cam = R p_board + t."""
    R, _ = cv2.Rodrigues(rvec)
    d = np.concatenate([rays, np.ones(rays.shape[:2] + (1,))], axis=2)
    s = (R[:, 2] @ tvec) / (d @ R[:, 2])  # ray length to the plane z_board = 0
    pb = (s[..., None] * d - tvec) @ R  # board coordinates of the hit
    ix, iy = np.floor(pb[..., 0] / SQUARE_M), np.floor(pb[..., 1] / SQUARE_M)
    cols, rows = PATTERN
    board = (ix >= -1) & (ix <= cols - 1) & (iy >= -1) & (iy <= rows - 1) & (s > 0)
    paper = (ix >= -2) & (ix <= cols) & (iy >= -2) & (iy <= rows) & (s > 0)
    img = np.full(s.shape, 110.0)
    img[paper] = 230.0
    img[board & ((ix + iy) % 2 == 0)] = 25.0
    img = img.reshape(H, SS, W, SS).mean(axis=(1, 3))
    img = cv2.GaussianBlur(img, (0, 0), 0.5) + rng.normal(0.0, 1.0, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _board_poses(rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    cols, rows = PATTERN
    centre = np.array([(cols - 1) * SQUARE_M / 2, (rows - 1) * SQUARE_M / 2, 0.0])
    out = []
    for a, b in _SPOTS:
        z = rng.uniform(0.55, 0.75)
        tilt = np.array([*rng.uniform(-0.5, 0.5, 2), 0.0])
        R = cv2.Rodrigues(tilt)[0] @ cv2.Rodrigues(np.array([0.0, 0.0,
                                                             rng.uniform(-0.4, 0.4)]))[0]
        out.append((cv2.Rodrigues(R)[0].ravel(), np.array([a * z, b * z, z]) - R @ centre))
    return out


@pytest.fixture(scope="module")
def board_views() -> list[np.ndarray]:
    rng = np.random.default_rng(3)
    rays = _rays(K_TRUE, D_TRUE)
    return [_render_board(rays, rv, tv, rng) for rv, tv in _board_poses(rng)]


def _distortion_field_px(K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Pixels of a grid of rays filling the image, through (K, D)."""
    x, y = np.meshgrid(np.linspace(-0.6, 0.6, 25), np.linspace(-0.36, 0.45, 17))
    pts = np.column_stack([x.ravel(), y.ravel(), np.ones(x.size)]).reshape(-1, 1, 3)
    px, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, D)
    return px.reshape(-1, 2)


# ============================================================================ intrinsics
def test_intrinsics_recover_the_rendering_camera(board_views):
    res = calibrate_intrinsics(board_views, PATTERN, SQUARE_M)
    assert res.rejected == () and len(res.used) == len(_SPOTS)
    K = res.K
    rel = {name: abs(K[i, j] / K_TRUE[i, j] - 1.0)
           for name, (i, j) in {"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2)}.items()}
    field = np.linalg.norm(_distortion_field_px(K, np.array(res.distortion))
                           - _distortion_field_px(K_TRUE, D_TRUE), axis=1)
    lens = np.linalg.norm(_distortion_field_px(K_TRUE, np.array(res.distortion))
                          - _distortion_field_px(K_TRUE, D_TRUE), axis=1)
    print(f"intrinsics from {len(res.used)} views: RMS {res.rms_px:.3f} px; relative errors "
          + ", ".join(f"{k} {v * 100:.3f} %" for k, v in rel.items())
          + f"; distortion {np.round(res.distortion, 5).tolist()} (true {D_TRUE.tolist()}); "
          f"over the image the calibrated camera maps rays within {field.max():.2f} px of the "
          f"true one, its distortion alone within {lens.max():.2f} px")
    assert max(rel.values()) < 0.01
    k1, k2, p1, p2, _ = res.distortion
    assert k1 < 0 < k2 and p2 < 0 < p1  # the sign pattern of the truth
    assert res.rms_px < 0.2
    assert field.max() < 1.5 and lens.max() < 0.5
    assert K[0, 1] == 0.0  # calibrateCamera estimates no skew


def test_intrinsics_cli_writes_a_calibration_file_that_reads_back(board_views, tmp_path,
                                                                   capsys):
    files = []
    for i, img in enumerate(board_views):
        files.append(str(tmp_path / f"view{i:02d}.png"))
        cv2.imwrite(files[-1], img)
    cv2.imwrite(str(tmp_path / "empty.png"), np.full((H, W), 110, np.uint8))
    out = tmp_path / "camera.yaml"
    rc = main(["intrinsics", *files, str(tmp_path / "empty.png"), "--pattern", "9x6",
               "--square-m", str(SQUARE_M), "-o", str(out), "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["views_used"] == len(files)
    assert summary["views_rejected"] == [str(tmp_path / "empty.png")]
    flat = load_calibration_yaml(out)
    assert (flat["camera.fx"], flat["camera.fy"], flat["camera.cx"], flat["camera.cy"]) == (
        summary["fx"], summary["fy"], summary["cx"], summary["cy"])
    assert flat["camera.distortion"] == summary["distortion"]
    assert (flat["camera.image_width"], flat["camera.image_height"]) == (W, H)
    s = CameraSettings.from_calibration_yaml(out)
    assert s.fx == pytest.approx(K_TRUE[0, 0], rel=0.01)
    assert "RMS reprojection error" in out.read_text()


def test_intrinsics_cli_refusals(tmp_path, capsys):
    blank = [str(tmp_path / f"b{i}.png") for i in range(3)]
    for f in blank:
        cv2.imwrite(f, np.full((H, W), 110, np.uint8))
    assert main(["intrinsics", *blank, "--pattern", "9x6", "--square-m", "0.03"]) == 1
    assert "found in 0 of 3 views" in capsys.readouterr().err
    small = str(tmp_path / "small.png")
    cv2.imwrite(small, np.full((100, 120), 110, np.uint8))
    assert main(["intrinsics", blank[0], small, "--pattern", "9x6", "--square-m", "0.03"]) == 2
    assert "120x100" in capsys.readouterr().err
    assert main(["intrinsics", blank[0], "--pattern", "9by6", "--square-m", "0.03"]) == 2
    assert "--pattern" in capsys.readouterr().err
    assert main(["intrinsics", str(tmp_path / "none.png"), "--pattern", "9x6",
                 "--square-m", "0.03"]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_calibration_yaml_round_trip_is_exact(tmp_path):
    s = CameraSettings(fx=612.25, fy=610.5, cx=371.0, cy=249.75, skew=0.1,
                       distortion=(-0.21, 0.05, 1e-4, -2e-4, 0.0))
    path = tmp_path / "c.yaml"
    write_calibration_yaml(path, s, comment="two\nlines")
    assert CameraSettings.from_calibration_yaml(path, base=s) == s
    assert calibration_yaml_text(s).startswith("image_width: 740\n")


# ============================================================================ pool pose
TRUTH = CameraSettings(position_m=(1.72, 1.31), height_m=3.55, yaw_rad=0.03)


def _marker_plane_error(settings: CameraSettings, seen_px: np.ndarray,
                        grid_xy: np.ndarray) -> np.ndarray:
    return np.linalg.norm(CameraModel(settings).pixel_to_pool(seen_px) - grid_xy, axis=1)


def _grid() -> np.ndarray:
    """Marker positions over the reachable pool (0.1 m from the walls)."""
    x, y = np.meshgrid(np.linspace(0.1, 3.4, 30), np.linspace(0.1, 2.4, 20))
    return np.column_stack([x.ravel(), y.ravel()])


def test_pool_pose_of_a_straight_down_camera():
    corners_px = CameraModel(TRUTH).project(pool_corner_points())
    intrinsics = TRUTH.replace(position_m=(0.0, 0.0), height_m=3.0, yaw_rad=1.0)  # ignored
    pose = solve_pool_pose(corners_px, intrinsics)
    s = pose.settings
    assert s.position_m == pytest.approx(TRUTH.position_m, abs=1e-6)
    assert s.height_m == pytest.approx(TRUTH.height_m, abs=1e-6)
    assert s.yaw_rad == pytest.approx(TRUTH.yaw_rad, abs=1e-8)
    assert math.degrees(pose.tilt_rad) < 1e-4 and pose.rms_px < 1e-6
    assert pose.center_m == pytest.approx((1.72, 1.31, 3.55), abs=1e-6)

    # corners clicked to +-0.5 px: placement within 1 cm / 0.5 deg, mapping within 1 cm
    rng = np.random.default_rng(7)
    g = _grid()
    seen = CameraModel(TRUTH).project(np.column_stack([g, np.full(len(g), 0.4)]))
    worst = np.zeros(4)
    for _ in range(10):
        pose = solve_pool_pose(corners_px + rng.uniform(-0.5, 0.5, corners_px.shape), TRUTH)
        s = pose.settings
        worst = np.maximum(worst, [
            math.dist(s.position_m, TRUTH.position_m), abs(s.height_m - TRUTH.height_m),
            abs(math.degrees(s.yaw_rad - TRUTH.yaw_rad)),
            _marker_plane_error(s, seen, g).max()])
    print(f"pool pose from corners clicked to +-0.5 px (10 trials): position within "
          f"{worst[0] * 1e3:.2f} mm, height {worst[1] * 1e3:.2f} mm, yaw {worst[2]:.3f} deg, "
          f"marker-plane mapping {worst[3] * 1e3:.2f} mm")
    assert worst[0] <= 0.01 and worst[1] <= 0.01 and worst[2] <= 0.5 and worst[3] <= 0.01


def _tilted_pose(tilt_rad: float, azimuth_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """(rvec, tvec) of TRUTH's camera with its optical axis tilted ``tilt_rad``."""
    axis = np.array([math.cos(azimuth_rad), math.sin(azimuth_rad), 0.0])
    R_wc = cv2.Rodrigues(axis * tilt_rad)[0] @ CameraModel(TRUTH).R_wc
    R_cw = R_wc.T
    return cv2.Rodrigues(R_cw)[0].ravel(), -R_cw @ np.array([1.72, 1.31, 3.55])


def test_pool_pose_of_a_tilted_camera_keeps_the_marker_plane_mapping():
    tilt = math.radians(0.5)
    rv, tv = _tilted_pose(tilt, 0.3)
    corners_px = _project_full(TRUTH, rv, tv, pool_corner_points())
    pose = solve_pool_pose(corners_px, TRUTH)
    assert math.degrees(pose.tilt_rad) == pytest.approx(0.5, abs=1e-6)
    assert pose.center_m == pytest.approx((1.72, 1.31, 3.55), abs=1e-6)
    g = _grid()
    seen = _project_full(TRUTH, rv, tv, np.column_stack([g, np.full(len(g), 0.4)]))
    fitted = _marker_plane_error(pose.settings, seen, g)
    naive = _marker_plane_error(TRUTH, seen, g)  # camera centre as camera.position_m
    print(f"0.5 deg tilt: marker-plane mapping of the fitted straight-down placement "
          f"{np.sqrt(np.mean(fitted**2)) * 1e3:.2f} mm RMS, {fitted.max() * 1e3:.2f} mm max; "
          f"of the camera centre {np.sqrt(np.mean(naive**2)) * 1e3:.1f} mm RMS; reported "
          f"nadir_max_m {pose.nadir_max_m * 1e3:.2f} mm")
    assert fitted.max() <= 0.01 and naive.min() > 0.02
    assert pose.nadir_max_m == pytest.approx(fitted.max(), abs=0.003)


def test_pool_cli_writes_camera_parameters(tmp_path, capsys):
    calib = tmp_path / "camera.yaml"
    write_calibration_yaml(calib, TRUTH)
    px = CameraModel(TRUTH).project(pool_corner_points())
    out = tmp_path / "pool.yaml"
    rc = main(["pool", "--calibration", str(calib), "--corners",
               *[f"{float(u)!r},{float(v)!r}" for u, v in px], "--marker-height-m", "0.35",
               "-o", str(out), "--json"])
    assert rc == 0, capsys.readouterr().err
    summary = json.loads(capsys.readouterr().out)
    back = CameraSettings.from_yaml(out, "localization")  # what the localization reads
    assert back.position_m == pytest.approx(TRUTH.position_m, abs=1e-6)
    assert back.height_m == pytest.approx(TRUTH.height_m, abs=1e-6)
    assert back.yaw_rad == pytest.approx(TRUTH.yaw_rad, abs=1e-8)
    assert back.marker_height_m == 0.35 and back.fx == TRUTH.fx
    assert summary["position_m"] == list(back.position_m)

    # the same from a CSV with pool coordinates, the corners in another order
    csv = tmp_path / "corners.csv"
    order = [2, 0, 3, 1]
    P = pool_corner_points()
    rows = [f"{float(px[i, 0])!r},{float(px[i, 1])!r},{P[i, 0]},{P[i, 1]}\n" for i in order]
    csv.write_text("u,v,x,y\n" + "".join(rows))
    assert main(["pool", "--calibration", str(calib), "--corners-csv", str(csv),
                 "-o", str(tmp_path / "p2.yaml")]) == 0
    assert CameraSettings.from_yaml(tmp_path / "p2.yaml").position_m == pytest.approx(
        TRUTH.position_m, abs=1e-6)
    capsys.readouterr()

    # corners in the wrong order do not fit a camera above the pool: refused, nothing written
    swapped = [f"{float(u)!r},{float(v)!r}" for u, v in px[[1, 0, 2, 3]]]
    bad = tmp_path / "bad.yaml"
    assert main(["pool", "--calibration", str(calib), "--corners", *swapped,
                 "-o", str(bad)]) == 1
    assert "corner order" in capsys.readouterr().err and not bad.exists()
    assert main(["pool", "--corners", "1,2", "3,4", "5", "7,8"]) == 2
    assert "'5' is not a pixel pair" in capsys.readouterr().err


def test_pool_cli_refuses_a_strongly_tilted_mount(tmp_path, capsys):
    rv, tv = _tilted_pose(math.radians(3.0), 1.0)
    px = _project_full(TRUTH, rv, tv, pool_corner_points())
    rc = main(["pool", "--corners", *[f"{float(u)!r},{float(v)!r}" for u, v in px]])
    assert rc == 1
    err = capsys.readouterr().err
    assert "tilted 3.00 deg" in err and "level the mount" in err


def test_solve_pool_pose_input_checks():
    with pytest.raises(ValueError, match="same number"):
        solve_pool_pose(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="shape"):
        solve_pool_pose(np.zeros((4, 3)))
    with pytest.raises(CalibrationError):
        solve_pool_pose(np.array([[100.0, 100.0], [100.0, 100.0], [100.0, 100.0],
                                  [100.0, 100.0]]))
