"""Calibrate the global camera (``bsr-camera-calibrate``): intrinsics, then its pose over the pool.

Two steps, two sub-commands:

``intrinsics``
    Checkerboard views (image files) -> camera matrix ``K`` and ``plumb_bob`` distortion
    ``(k1, k2, p1, p2, k3)`` with OpenCV (``findChessboardCorners`` + ``cornerSubPix`` +
    ``calibrateCamera``), the RMS reprojection error over all corners, and a ROS
    ``camera_calibration`` YAML file (:func:`calibration_yaml_text`) that
    :func:`bsr_localization.camera.load_calibration_yaml`,
    :meth:`~bsr_localization.camera.CameraSettings.from_calibration_yaml` and the camera node's
    ``camera.calibration_file`` read. ``calibrateCamera`` estimates no skew, so ``K[0, 1] = 0``.

``pool``
    The pixel coordinates of the four pool corners (marked by hand on one image of the empty
    pool), the pool size and the intrinsics -> the camera's pose in ``pool``
    (:func:`solve_pool_pose`) and a ROS 2 parameter file with every ``camera.*`` value for the
    localization (and the simulator), read back through
    :meth:`~bsr_localization.camera.CameraSettings.from_yaml` before the tool reports success.

Pool step in detail
-------------------
The corners are taken in the order ``(0, 0)``, ``(L, 0)``, ``(L, W)``, ``(0, W)`` of the
``pool`` frame (origin at a floor corner, x along the length ``L``, y across the width ``W``;
seen from above the order runs counter-clockwise), at height ``--corner-height-m`` above the
pool floor. The default, 0, takes the floor corners of the empty pool: with the default camera
(3.6 m above the floor) the rim corners lie outside the 740 x 500 image, the floor corners at
u = 90-649 px, v = 40-436 px. With water in the pool, give their apparent height instead
(about a quarter of the water depth, refraction lifts the floor). A CSV may instead give any
four or more points with known pool coordinates (columns ``u,v,x,y[,z]``).

1. The marked pixels are undistorted exactly (:meth:`CameraModel.undistort_normalized`, skew
   included), and ``cv2.solvePnPGeneric`` (``SOLVEPNP_IPPE`` for coplanar points, else
   ``SOLVEPNP_SQPNP``) followed by ``cv2.solvePnPRefineLM`` gives the full 6-DOF pose; of
   IPPE's two solutions the one with the camera above the points and the smaller error wins.
2. The camera model of :mod:`bsr_localization.camera` looks straight down (position, height,
   yaw only). A real mount is tilted a little, and the tilt moves every point by about
   ``(height - marker height) * tilt``: with the camera centre written as
   ``camera.position_m``, 0.5 deg of tilt puts the localization 2.9 cm RMS off over the
   reachable pool, three times the 1 cm budget. So the ``camera.*`` placement is instead the
   straight-down camera that best reproduces the solved camera's view of the *marker plane*
   (least squares on the pixels of a 15 x 11 grid of marker-plane points over the pool,
   :func:`fit_nadir`): at 0.5 deg of tilt it is 2.6 mm RMS (6.9 mm max, the keystone towards
   the pool's corners) off, reported as ``nadir_rms_m`` / ``nadir_max_m``. Without tilt the
   fit returns the PnP pose itself.

Four corners clicked to +-0.5 px (uniform) give, with the default camera, a mapping of the
marker plane within 4.5 mm of the truth over the reachable pool (10 trials; position within
3.9 mm, height 1.6 mm, yaw 0.05 deg).

The tool refuses (exit 1, nothing written) when the corners do not fit a camera above the pool
(reprojection RMS above ``--max-rms-px``: a wrong order, a wrong pool size, wrong intrinsics) or
when the straight-down model cannot represent the mount (``nadir_max_m`` above
``--max-nadir-m``, default 1 cm).

Exit status: 0 on success, 1 when the calibration fails (too few usable views, residuals too
large), 2 on bad input (missing file, unreadable image, bad argument), with one line on stderr.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from numpy.typing import ArrayLike, NDArray

from bsr_model.config import ConfigError

from .camera import (
    POOL_LENGTH_M,
    POOL_WIDTH_M,
    CameraModel,
    CameraSettings,
)
from .detection import as_mono8

__all__ = [
    "CalibrationError",
    "IntrinsicsResult",
    "PoolPose",
    "board_points",
    "calibrate_intrinsics",
    "calibration_yaml_text",
    "find_board_corners",
    "fit_nadir",
    "main",
    "params_yaml_text",
    "pool_corner_points",
    "read_points_csv",
    "solve_pool_pose",
    "write_calibration_yaml",
    "write_params_yaml",
]

PROG = "bsr-camera-calibrate"
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
_CALIB_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 200, 1e-12)
_MIN_VIEWS = 3
_NADIR_GRID = (15, 11)  # marker-plane points along x, y for the straight-down fit


class CalibrationError(RuntimeError):
    """The data do not give a usable calibration (too few views, residuals too large)."""


# ============================================================================ intrinsics
def board_points(pattern: tuple[int, int], square_m: float) -> NDArray:
    """Inner-corner positions of a checkerboard in its own plane.

    Parameters
    ----------
    pattern : (int, int)
        Inner corners per row and per column ``(cols, rows)``, as ``findChessboardCorners``.
    square_m : float
        Side of one square [m].

    Returns
    -------
    ndarray, shape (cols * rows, 3), float32
        ``(x, y, 0)`` [m], row by row (x fastest), the order ``findChessboardCorners`` reports.
    """
    cols, rows = _pattern(pattern)
    if not (math.isfinite(square_m) and square_m > 0):
        raise ConfigError(f"square size must be > 0 m, got {square_m}")
    gx, gy = np.meshgrid(np.arange(cols), np.arange(rows))
    pts = np.zeros((cols * rows, 3), np.float32)
    pts[:, 0] = gx.ravel() * square_m
    pts[:, 1] = gy.ravel() * square_m
    return pts


def _pattern(pattern: Sequence[int]) -> tuple[int, int]:
    if len(pattern) != 2 or any(isinstance(v, bool) or int(v) != v or v < 2 for v in pattern):
        raise ConfigError(f"board pattern must be two integers >= 2 (inner corners), "
                          f"got {tuple(pattern)}")
    return int(pattern[0]), int(pattern[1])


def find_board_corners(image: NDArray, pattern: tuple[int, int]) -> NDArray | None:
    """Checkerboard inner corners refined to sub-pixel precision.

    ``cv2.findChessboardCorners`` (adaptive threshold, normalized image), then
    ``cv2.cornerSubPix`` with a search window of 40 % of the smallest corner spacing
    (at most 11 px half-width), so small boards are not pulled across a square.

    Parameters
    ----------
    image : ndarray
        mono8 ``(H, W)`` or bgr8 ``(H, W, 3)``.
    pattern : (int, int)
        Inner corners ``(cols, rows)``.

    Returns
    -------
    ndarray, shape (cols * rows, 2), float32, or None
        Corner pixels ``(u, v)`` in ``findChessboardCorners`` order; ``None`` if the board was
        not found.
    """
    gray = as_mono8(image)
    cols, rows = _pattern(pattern)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, (cols, rows), None, flags)
    if not found or corners is None:
        return None
    grid = corners.reshape(rows, cols, 2)
    spacing = min(float(np.min(np.linalg.norm(np.diff(grid, axis=1), axis=2))),
                  float(np.min(np.linalg.norm(np.diff(grid, axis=0), axis=2))))
    win = int(max(2, min(11, math.floor(0.4 * spacing))))
    refined = cv2.cornerSubPix(gray, corners.astype(np.float32), (win, win), (-1, -1),
                               _SUBPIX_CRITERIA)
    return refined.reshape(-1, 2)


@dataclass(frozen=True)
class IntrinsicsResult:
    """Result of :func:`calibrate_intrinsics`.

    Attributes
    ----------
    K : ndarray, shape (3, 3)
        Camera matrix [px] (no skew).
    distortion : tuple of 5 float
        ``(k1, k2, p1, p2, k3)``.
    image_size : (int, int)
        ``(width, height)`` [px].
    rms_px : float
        RMS reprojection error over every corner of every used view [px].
    view_rms_px : tuple of float
        RMS reprojection error per used view [px].
    used : tuple of str
        Names of the views whose board was found.
    rejected : tuple of str
        Names of the views without a (complete) board.
    """

    K: NDArray
    distortion: tuple[float, ...]
    image_size: tuple[int, int]
    rms_px: float
    view_rms_px: tuple[float, ...]
    used: tuple[str, ...]
    rejected: tuple[str, ...]

    def settings(self, base: CameraSettings | None = None) -> CameraSettings:
        """The intrinsics as :class:`CameraSettings` (placement from ``base``), validated."""
        K = self.K
        return (base or CameraSettings()).replace(
            fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]),
            skew=float(K[0, 1]), distortion=tuple(float(v) for v in self.distortion),
            image_width=int(self.image_size[0]), image_height=int(self.image_size[1]))


def calibrate_intrinsics(
    images: Sequence[NDArray],
    pattern: tuple[int, int],
    square_m: float,
    names: Sequence[str] | None = None,
    fix_k3: bool = False,
    zero_tangent: bool = False,
) -> IntrinsicsResult:
    """Camera matrix and ``plumb_bob`` distortion from checkerboard views.

    Parameters
    ----------
    images : sequence of ndarray
        Views of the board (mono8 or bgr8, all the same size).
    pattern : (int, int)
        Inner corners ``(cols, rows)``.
    square_m : float
        Square side [m] (sets the scale of the board poses only; ``K`` does not depend on it).
    names : sequence of str, optional
        A name per view for the report (default ``view 0``, ``view 1``, ...).
    fix_k3 : bool
        Hold ``k3 = 0`` (advisable when the views do not reach the image corners).
    zero_tangent : bool
        Hold ``p1 = p2 = 0``.

    Returns
    -------
    IntrinsicsResult

    Raises
    ------
    ValueError
        Views of different sizes or of a bad type.
    CalibrationError
        Fewer than three views with a complete board.
    """
    if names is None:
        names = [f"view {i}" for i in range(len(images))]
    if len(names) != len(images):
        raise ValueError(f"got {len(names)} names for {len(images)} images")
    obj = board_points(pattern, square_m)
    size: tuple[int, int] | None = None
    obj_pts, img_pts, used, rejected = [], [], [], []
    for img, name in zip(images, names, strict=True):
        gray = as_mono8(img)
        here = (int(gray.shape[1]), int(gray.shape[0]))
        if size is None:
            size = here
        elif here != size:
            raise ValueError(f"{name}: image is {here[0]}x{here[1]}, the first was "
                             f"{size[0]}x{size[1]}")
        corners = find_board_corners(gray, pattern)
        if corners is None:
            rejected.append(name)
            continue
        obj_pts.append(obj)
        img_pts.append(corners.reshape(-1, 1, 2).astype(np.float32))
        used.append(name)
    if len(used) < _MIN_VIEWS:
        raise CalibrationError(
            f"the {pattern[0]}x{pattern[1]} board was found in {len(used)} of {len(images)} "
            f"views; at least {_MIN_VIEWS} are needed (check --pattern: inner corners)")
    flags = 0
    if fix_k3:
        flags |= cv2.CALIB_FIX_K3
    if zero_tangent:
        flags |= cv2.CALIB_ZERO_TANGENT_DIST
    size = size or (0, 0)  # set by the loop (at least three views were used)
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj_pts, img_pts, size, None, None,
                                                     flags=flags, criteria=_CALIB_CRITERIA)
    dist = np.asarray(dist, float).ravel()
    d5 = tuple(float(v) for v in (list(dist[:5]) + [0.0] * max(0, 5 - dist.size)))
    view_rms = []
    for o, ip, rv, tv in zip(obj_pts, img_pts, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(o, rv, tv, K, dist)
        view_rms.append(float(np.sqrt(np.mean(np.sum((proj - ip) ** 2, axis=2)))))
    return IntrinsicsResult(K=np.asarray(K, float), distortion=d5, image_size=size,
                            rms_px=float(rms), view_rms_px=tuple(view_rms), used=tuple(used),
                            rejected=tuple(rejected))


def _fmt_list(values: Sequence[float]) -> str:
    return "[" + ", ".join(repr(float(v)) for v in values) + "]"


def calibration_yaml_text(settings: CameraSettings, camera_name: str = "bsr_global",
                          comment: str = "") -> str:
    """A ROS ``camera_calibration`` YAML file of the intrinsics and image size of ``settings``.

    The format of :func:`bsr_localization.camera.load_calibration_yaml` (and of
    ``camera_info_manager``): ``image_width``, ``image_height``, ``camera_name``,
    ``camera_matrix`` (3x3 with skew, row-major), ``distortion_model: plumb_bob``,
    ``distortion_coefficients`` (k1, k2, p1, p2, k3), ``rectification_matrix`` (identity),
    ``projection_matrix`` (``[K | 0]``). Numbers are written with ``repr``, so they read back
    bit for bit.
    """
    info = CameraModel(settings).to_camera_info()
    head = "".join(f"# {line}\n" for line in comment.splitlines()) if comment else ""
    return (
        f"{head}image_width: {info['width']}\n"
        f"image_height: {info['height']}\n"
        f"camera_name: {json.dumps(camera_name)}\n"
        f"camera_matrix:\n  rows: 3\n  cols: 3\n  data: {_fmt_list(info['k'])}\n"
        f"distortion_model: plumb_bob\n"
        f"distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: {_fmt_list(info['d'])}\n"
        f"rectification_matrix:\n  rows: 3\n  cols: 3\n  data: {_fmt_list(info['r'])}\n"
        f"projection_matrix:\n  rows: 3\n  cols: 4\n  data: {_fmt_list(info['p'])}\n"
    )


def write_calibration_yaml(path: str | Path, settings: CameraSettings,
                           camera_name: str = "bsr_global", comment: str = "") -> None:
    """Write :func:`calibration_yaml_text` to ``path`` and check that it reads back.

    Raises
    ------
    CalibrationError
        If :meth:`CameraSettings.from_calibration_yaml` does not return the same intrinsics.
    """
    path = Path(path)
    path.write_text(calibration_yaml_text(settings, camera_name, comment))
    back = CameraSettings.from_calibration_yaml(path, base=settings)
    if back != settings:
        raise CalibrationError(f"'{path}' does not read back as written: {back} != {settings}")


# ============================================================================ pool pose
def pool_corner_points(length_m: float = POOL_LENGTH_M, width_m: float = POOL_WIDTH_M,
                       height_m: float = 0.0) -> NDArray:
    """The pool's corners ``(0, 0)``, ``(L, 0)``, ``(L, W)``, ``(0, W)`` at ``height_m``.

    Returns
    -------
    ndarray, shape (4, 3)
        Points in ``pool`` [m].
    """
    for name, v in (("pool length", length_m), ("pool width", width_m)):
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f"{name} must be > 0 m, got {v}")
    if not math.isfinite(height_m):
        raise ConfigError(f"corner height must be finite, got {height_m}")
    L, W, z = float(length_m), float(width_m), float(height_m)
    return np.array([[0.0, 0.0, z], [L, 0.0, z], [L, W, z], [0.0, W, z]])


@dataclass(frozen=True)
class PoolPose:
    """Result of :func:`solve_pool_pose`.

    Attributes
    ----------
    settings : CameraSettings
        The intrinsics with the fitted straight-down placement (``position_m``, ``height_m``,
        ``yaw_rad``; ``marker_height_m`` as requested): the ``camera.*`` values to write.
    center_m : tuple of 3 float
        Camera centre of the full (PnP) pose in ``pool`` [m].
    yaw_rad : float
        Image u axis of the full pose from pool +x, CCW seen from above [rad].
    tilt_rad : float
        Angle between the full pose's optical axis and straight down [rad].
    rvec, tvec : tuple of 3 float
        Full pose, ``p_cam = R(rvec) p_pool + tvec``.
    rms_px : float
        RMS reprojection error of the marked points under the full pose [px].
    nadir_rms_px, nadir_max_px : float
        RMS and largest pixel difference between the straight-down model (``settings``) and
        the full pose over a grid of marker-plane points covering the pool [px].
    nadir_rms_m, nadir_max_m : float
        The same on the marker plane [m]: where the straight-down model puts the pixels at
        which the full pose sees the grid points, against the points.
    points_rms_px : float
        RMS reprojection error of the marked points under the straight-down model [px].
    """

    settings: CameraSettings
    center_m: tuple[float, float, float]
    yaw_rad: float
    tilt_rad: float
    rvec: tuple[float, float, float]
    tvec: tuple[float, float, float]
    rms_px: float
    nadir_rms_px: float
    nadir_max_px: float
    nadir_rms_m: float
    nadir_max_m: float
    points_rms_px: float

    def summary(self) -> dict[str, Any]:
        """The numbers as a JSON-able dict (placement, residuals)."""
        s = self.settings
        return {
            "position_m": list(s.position_m), "height_m": s.height_m, "yaw_rad": s.yaw_rad,
            "marker_height_m": s.marker_height_m, "center_m": list(self.center_m),
            "pnp_yaw_rad": self.yaw_rad, "tilt_deg": math.degrees(self.tilt_rad),
            "rms_px": self.rms_px, "points_rms_px": self.points_rms_px,
            "nadir_rms_px": self.nadir_rms_px, "nadir_max_px": self.nadir_max_px,
            "nadir_rms_m": self.nadir_rms_m, "nadir_max_m": self.nadir_max_m,
        }


def _project_full(settings: CameraSettings, rvec: NDArray, tvec: NDArray,
                  points: NDArray, model: CameraModel | None = None) -> NDArray:
    """Distorted pixels of ``points`` under a full pose, with the skew of ``settings``."""
    ideal, _ = cv2.projectPoints(np.asarray(points, float).reshape(-1, 1, 3),
                                 np.asarray(rvec, float), np.asarray(tvec, float),
                                 np.eye(3), None)
    d = (model or CameraModel(settings)).distort_normalized(ideal.reshape(-1, 2))
    u = settings.fx * d[:, 0] + settings.skew * d[:, 1] + settings.cx
    v = settings.fy * d[:, 1] + settings.cy
    return np.column_stack([u, v])


def _nadir_pose(x: float, y: float, height: float, yaw: float) -> tuple[NDArray, NDArray]:
    """``(rvec, tvec)`` of the straight-down camera of :class:`CameraModel` at a placement."""
    c, s = math.cos(yaw), math.sin(yaw)
    R_cw = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])  # symmetric: = R_wc
    rvec, _ = cv2.Rodrigues(R_cw)
    return rvec.ravel(), -R_cw @ np.array([x, y, height])


def _rms(a: NDArray, b: NDArray) -> float:
    return float(np.sqrt(np.mean(np.sum((np.asarray(a) - np.asarray(b)) ** 2, axis=1))))


def _marker_grid(settings: CameraSettings, length_m: float, width_m: float) -> NDArray:
    nx, ny = _NADIR_GRID
    gx, gy = np.meshgrid(np.linspace(0.0, length_m, nx), np.linspace(0.0, width_m, ny))
    return np.column_stack([gx.ravel(), gy.ravel(),
                            np.full(gx.size, settings.marker_height_m)])


def fit_nadir(settings: CameraSettings, rvec: ArrayLike, tvec: ArrayLike,
              points_pool: ArrayLike) -> CameraSettings:
    """The straight-down placement that best reproduces a full pose's pixels of some points.

    Least squares (``scipy.optimize.least_squares``) over ``camera.position_m``,
    ``camera.height_m`` and ``camera.yaw_rad`` of the pixel differences between
    :meth:`CameraModel.project` and the full pose ``(rvec, tvec)``, started from the full
    pose's centre and yaw.

    Parameters
    ----------
    settings : CameraSettings
        Intrinsics and marker height (its placement is replaced).
    rvec, tvec : array_like, shape (3,)
        Full pose, ``p_cam = R(rvec) p_pool + tvec``.
    points_pool : array_like, shape (N, 3)
        Points [m] in ``pool`` to match (e.g. a grid on the marker plane).

    Returns
    -------
    CameraSettings
    """
    from scipy.optimize import least_squares

    rvec = np.asarray(rvec, float).reshape(3)
    tvec = np.asarray(tvec, float).reshape(3)
    P = np.asarray(points_pool, float)
    model = CameraModel(settings)
    target = _project_full(settings, rvec, tvec, P, model)
    R_cw, _ = cv2.Rodrigues(rvec)
    C = -R_cw.T @ tvec
    x_cam = R_cw.T[:, 0]
    yaw0 = math.atan2(x_cam[1], x_cam[0])

    def residual(p: NDArray) -> NDArray:
        rv, tv = _nadir_pose(*p)
        return (_project_full(settings, rv, tv, P, model) - target).ravel()

    sol = least_squares(residual, np.array([C[0], C[1], C[2], yaw0]),
                        x_scale=np.array([0.1, 0.1, 0.1, 0.01]), xtol=1e-14, ftol=1e-14,
                        gtol=1e-14)
    x, y, h, yaw = (float(v) for v in sol.x)
    return settings.replace(position_m=(x, y), height_m=h,
                            yaw_rad=math.remainder(yaw, 2.0 * math.pi))


def solve_pool_pose(
    pixels: ArrayLike,
    settings: CameraSettings | None = None,
    points_pool: ArrayLike | None = None,
    *,
    length_m: float = POOL_LENGTH_M,
    width_m: float = POOL_WIDTH_M,
    corner_height_m: float = 0.0,
    marker_height_m: float | None = None,
) -> PoolPose:
    """The camera's pose over the pool from marked pool corners (or other known points).

    Parameters
    ----------
    pixels : array_like, shape (N, 2)
        Marked distorted pixels ``(u, v)`` [px]; with ``points_pool`` omitted, the four corners
        in the order ``(0, 0)``, ``(L, 0)``, ``(L, W)``, ``(0, W)``.
    settings : CameraSettings, optional
        Intrinsics (default: Table 2); its placement is ignored, its marker height used unless
        ``marker_height_m`` is given.
    points_pool : array_like, shape (N, 3), optional
        Pool coordinates [m] of the marked points (N >= 4); default
        :func:`pool_corner_points` ``(length_m, width_m, corner_height_m)``.
    length_m, width_m : float
        Pool size [m] (corners only).
    corner_height_m : float
        Height of the marked corners above the pool floor [m] (default: the floor).
    marker_height_m : float, optional
        Marker plane above the pool floor [m] for the written settings.

    Returns
    -------
    PoolPose

    Raises
    ------
    ValueError
        Bad shapes, non-finite values, or pixels that cannot be undistorted.
    CalibrationError
        No pose with the camera above the points.
    """
    base = settings or CameraSettings()
    if marker_height_m is not None:
        base = base.replace(marker_height_m=float(marker_height_m))
    px = np.asarray(pixels, float)
    if points_pool is None:
        P = pool_corner_points(length_m, width_m, corner_height_m)
    else:
        P = np.asarray(points_pool, float)
    if px.ndim != 2 or px.shape[1] != 2 or not np.all(np.isfinite(px)):
        raise ValueError(f"pixels must be finite with shape (N, 2), got shape {px.shape}")
    if P.ndim != 2 or P.shape[1] != 3 or not np.all(np.isfinite(P)):
        raise ValueError(f"pool points must be finite with shape (N, 3), got shape {P.shape}")
    if P.shape[0] != px.shape[0] or P.shape[0] < 4:
        raise ValueError(f"need the same number (>= 4) of pixels and pool points, got "
                         f"{px.shape[0]} and {P.shape[0]}")
    model = CameraModel(base)
    norm = model.undistort_normalized(px)
    if not np.all(np.isfinite(norm)):
        bad = np.nonzero(~np.all(np.isfinite(norm), axis=1))[0].tolist()
        raise ValueError(f"marked pixel(s) {bad} cannot be undistorted with these intrinsics")
    planar = float(np.ptp(P[:, 2])) < 1e-9
    method = cv2.SOLVEPNP_IPPE if planar else cv2.SOLVEPNP_SQPNP
    obj = P.reshape(-1, 1, 3).astype(np.float64)
    img = norm.reshape(-1, 1, 2).astype(np.float64)
    n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, np.eye(3), None, flags=method)
    best: tuple[float, NDArray, NDArray] | None = None
    for rv, tv in zip(rvecs[:n], tvecs[:n], strict=True):
        if not (np.all(np.isfinite(rv)) and np.all(np.isfinite(tv))):
            continue  # degenerate points (coincident, collinear)
        rv, tv = cv2.solvePnPRefineLM(obj, img, np.eye(3), None, rv.copy(), tv.copy())
        if not (np.all(np.isfinite(rv)) and np.all(np.isfinite(tv))):
            continue
        R_cw, _ = cv2.Rodrigues(rv)
        C = -R_cw.T @ tv.ravel()
        depth = (P - C) @ R_cw.T[:, 2]  # along the optical axis
        if C[2] <= float(P[:, 2].max()) or np.any(depth <= 0):
            continue
        err = _rms(_project_full(base, rv, tv, P), px)
        if best is None or err < best[0]:
            best = (err, rv.ravel(), tv.ravel())
    if best is None:
        raise CalibrationError("no camera pose above the marked points fits them (check the "
                               "corner order (0,0), (L,0), (L,W), (0,W))")
    err, rv, tv = best
    R_cw, _ = cv2.Rodrigues(rv)
    R_wc = R_cw.T
    C = -R_wc @ tv
    yaw = math.atan2(R_wc[1, 0], R_wc[0, 0])
    tilt = math.acos(max(-1.0, min(1.0, -R_wc[2, 2])))
    grid = _marker_grid(base, float(np.ptp(P[:, 0])) or length_m,
                        float(np.ptp(P[:, 1])) or width_m)
    grid[:, :2] += P[:, :2].min(axis=0)
    nadir = fit_nadir(base, rv, tv, grid)
    nadir_model = CameraModel(nadir)
    seen = _project_full(base, rv, tv, grid)
    dist = np.linalg.norm(nadir_model.project(grid) - seen, axis=1)
    dist_m = np.linalg.norm(nadir_model.pixel_to_pool(seen) - grid[:, :2], axis=1)
    return PoolPose(
        settings=nadir, center_m=(float(C[0]), float(C[1]), float(C[2])), yaw_rad=yaw,
        tilt_rad=tilt, rvec=tuple(float(v) for v in rv), tvec=tuple(float(v) for v in tv),
        rms_px=err, nadir_rms_px=float(np.sqrt(np.mean(dist**2))),
        nadir_max_px=float(dist.max()), nadir_rms_m=float(np.sqrt(np.mean(dist_m**2))),
        nadir_max_m=float(dist_m.max()), points_rms_px=_rms(nadir_model.project(P), px))


def params_yaml_text(settings: CameraSettings, section: str = "/**", comment: str = "") -> str:
    """A ROS 2 parameter file with every ``camera.*`` value of ``settings`` in ``section``."""
    flat = settings.to_flat()
    cam = {k.split(".", 1)[1]: v for k, v in flat.items()}
    lines = [f"# {line}" for line in comment.splitlines()] if comment else []
    lines += [f"{json.dumps(section)}:", "  ros__parameters:", "    camera:"]
    for key, value in cam.items():
        if isinstance(value, list):
            text = _fmt_list(value)
        elif isinstance(value, float):
            text = repr(value)
        else:
            text = str(value)
        lines.append(f"      {key}: {text}")
    return "\n".join(lines) + "\n"


def write_params_yaml(path: str | Path, settings: CameraSettings, section: str = "/**",
                      comment: str = "") -> None:
    """Write :func:`params_yaml_text` and check that :meth:`CameraSettings.from_yaml` reads it
    back equal.

    Raises
    ------
    CalibrationError
        If the file does not read back as written.
    """
    path = Path(path)
    path.write_text(params_yaml_text(settings, section, comment))
    node = section.rsplit("/", 1)[-1] if section != "/**" else None
    back = CameraSettings.from_yaml(path, node)
    if back != settings:
        raise CalibrationError(f"'{path}' does not read back as written: {back} != {settings}")


def read_points_csv(path: str | Path) -> tuple[NDArray, NDArray | None]:
    """Marked points from a CSV with a header: ``u,v`` (the four corners, in order) or
    ``u,v,x,y[,z]`` (pixels and their pool coordinates [m]; z defaults to the corner height).

    Returns
    -------
    pixels : ndarray, shape (N, 2)
    pool_xy_z : ndarray, shape (N, 3) with NaN z where absent, or None for plain corners
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"corner file '{path}' does not exist")
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        cols = [c.strip() for c in (reader.fieldnames or [])]
        if "u" not in cols or "v" not in cols:
            raise ConfigError(f"corner file '{path}' needs a header with columns u,v "
                              f"(and optionally x,y,z), got {cols}")
        has_xy = "x" in cols and "y" in cols
        px, pool = [], []
        for i, row in enumerate(reader, start=2):
            row = {k.strip(): (v or "").strip() for k, v in row.items() if k is not None}
            try:
                px.append((float(row["u"]), float(row["v"])))
                if has_xy:
                    z = float(row["z"]) if row.get("z") else math.nan
                    pool.append((float(row["x"]), float(row["y"]), z))
            except ValueError as exc:
                raise ConfigError(f"corner file '{path}' line {i}: {exc}") from exc
    pixels = np.array(px, float).reshape(-1, 2)
    if not has_xy and pixels.shape[0] != 4:
        raise ConfigError(f"corner file '{path}' must list the 4 pool corners (u,v), got "
                          f"{pixels.shape[0]} rows")
    return pixels, (np.array(pool, float).reshape(-1, 3) if has_xy else None)


# ============================================================================ CLI
def _parse_corners(items: Sequence[str]) -> NDArray:
    if len(items) != 4:
        raise ConfigError(f"--corners needs 4 pixel pairs u,v, got {len(items)}")
    out = []
    for it in items:
        parts = it.split(",")
        try:
            if len(parts) != 2:
                raise ValueError(it)
            out.append((float(parts[0]), float(parts[1])))
        except ValueError as exc:
            raise ConfigError(f"--corners: '{it}' is not a pixel pair u,v") from exc
    return np.array(out)


def _parse_pattern(text: str) -> tuple[int, int]:
    try:
        a, b = text.lower().split("x")
        return _pattern((int(a), int(b)))
    except ValueError as exc:
        raise ConfigError(f"--pattern must be COLSxROWS inner corners (e.g. 9x6), got "
                          f"'{text}'") from exc


def _read_image(path: str) -> NDArray:
    if not Path(path).is_file():
        raise ConfigError(f"image '{path}' does not exist")
    img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ConfigError(f"image '{path}' cannot be read by OpenCV")
    return img


def _base_settings(calibration: str | None, params: str | None) -> CameraSettings:
    base = CameraSettings.from_yaml(params) if params else CameraSettings()
    if calibration:
        base = CameraSettings.from_calibration_yaml(calibration, base=base)
    return base


def _cmd_intrinsics(args: argparse.Namespace) -> dict[str, Any]:
    pattern = _parse_pattern(args.pattern)
    images = [_read_image(p) for p in args.images]
    res = calibrate_intrinsics(images, pattern, args.square_m, names=list(args.images),
                               fix_k3=args.fix_k3, zero_tangent=args.zero_tangent)
    settings = res.settings(_base_settings(None, args.params))
    summary = {"rms_px": res.rms_px, "views_used": len(res.used),
               "views_rejected": list(res.rejected),
               "view_rms_px": list(res.view_rms_px), "fx": settings.fx, "fy": settings.fy,
               "cx": settings.cx, "cy": settings.cy, "distortion": list(settings.distortion),
               "image_width": settings.image_width, "image_height": settings.image_height}
    if args.output:
        comment = (f"Written by {PROG} intrinsics: {len(res.used)} views of a "
                   f"{pattern[0]}x{pattern[1]} board ({args.square_m} m squares), RMS "
                   f"reprojection error {res.rms_px:.4f} px.")
        write_calibration_yaml(args.output, settings, args.camera_name, comment)
        summary["output"] = str(args.output)
    return summary


def _cmd_pool(args: argparse.Namespace) -> dict[str, Any]:
    base = _base_settings(args.calibration, args.params)
    pool_pts = None
    if args.corners_csv:
        pixels, pool = read_points_csv(args.corners_csv)
        if pool is not None:
            pool[np.isnan(pool[:, 2]), 2] = args.corner_height_m
            pool_pts = pool
    elif args.corners:
        pixels = _parse_corners(args.corners)
    else:
        raise ConfigError("give the marked corners with --corners or --corners-csv")
    length, width = args.pool_size
    try:
        pose = solve_pool_pose(pixels, base, pool_pts, length_m=length, width_m=width,
                               corner_height_m=args.corner_height_m,
                               marker_height_m=args.marker_height_m)
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    summary = pose.summary()
    if pose.rms_px > args.max_rms_px:
        raise CalibrationError(
            f"the marked points do not fit a camera pose: reprojection RMS {pose.rms_px:.2f} px "
            f"> --max-rms-px {args.max_rms_px} (check the corner order (0,0), (L,0), (L,W), "
            f"(0,W), --pool-size, --corner-height-m and the intrinsics)")
    if pose.nadir_max_m > args.max_nadir_m:
        raise CalibrationError(
            f"the camera is tilted {math.degrees(pose.tilt_rad):.2f} deg from straight down; "
            f"the straight-down camera model is off by up to {pose.nadir_max_m * 1e3:.1f} mm "
            f"on the marker plane (> --max-nadir-m {args.max_nadir_m}): level the mount")
    if args.output:
        comment = (f"Camera placement over the pool, written by {PROG} pool.\n"
                   f"Full pose: centre {[round(v, 4) for v in pose.center_m]} m, tilt "
                   f"{math.degrees(pose.tilt_rad):.3f} deg, corner RMS {pose.rms_px:.3f} px;\n"
                   f"straight-down model: up to {pose.nadir_max_m * 1e3:.2f} mm from it on "
                   f"the marker plane.")
        write_params_yaml(args.output, pose.settings, args.section, comment)
        summary["output"] = str(args.output)
    return summary


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=PROG, description="Calibrate the global camera: "
                                 "intrinsics from checkerboard images, then its pose over "
                                 "the pool from the marked pool corners.")
    sub = ap.add_subparsers(dest="command", required=True)

    a = sub.add_parser("intrinsics", help="K and plumb_bob distortion from checkerboard "
                       "images; writes a ROS camera calibration YAML")
    a.add_argument("images", nargs="+", help="checkerboard views (image files)")
    a.add_argument("--pattern", required=True, help="inner corners COLSxROWS, e.g. 9x6")
    a.add_argument("--square-m", type=float, required=True, help="square side [m]")
    a.add_argument("-o", "--output", help="calibration YAML to write")
    a.add_argument("--camera-name", default="bsr_global", help="camera_name in the YAML")
    a.add_argument("--params", help="ROS parameter file whose camera.* placement to keep")
    a.add_argument("--fix-k3", action="store_true", help="hold k3 = 0")
    a.add_argument("--zero-tangent", action="store_true", help="hold p1 = p2 = 0")
    a.add_argument("--json", action="store_true", help="print the result as one JSON object")

    p = sub.add_parser("pool", help="camera position, height and yaw over the pool from the "
                       "marked pool corners; writes a ROS parameter file with camera.*")
    p.add_argument("--corners", nargs=4, metavar="U,V",
                   help="pixels of the corners (0,0) (L,0) (L,W) (0,W), e.g. 26.1,484.7")
    p.add_argument("--corners-csv", help="CSV with header u,v (4 corners in order) or "
                   "u,v,x,y[,z] (any >= 4 points with pool coordinates [m])")
    p.add_argument("--calibration", help="calibration YAML with the intrinsics "
                   "(default: camera.* of --params, else Table 2)")
    p.add_argument("--params", help="ROS parameter file with camera.* to start from")
    p.add_argument("--pool-size", type=float, nargs=2, metavar=("L", "W"),
                   default=(POOL_LENGTH_M, POOL_WIDTH_M), help="pool length and width [m]")
    p.add_argument("--corner-height-m", type=float, default=0.0,
                   help="height of the marked corners above the pool floor [m] (default "
                   "%(default)s: the floor corners; with water in the pool their apparent "
                   "height, about a quarter of the water depth)")
    p.add_argument("--marker-height-m", type=float, default=None,
                   help="marker plane above the pool floor [m] (default: from --params, "
                   "else 0.4)")
    p.add_argument("--max-rms-px", type=float, default=3.0,
                   help="refuse a corner reprojection RMS above this [px]")
    p.add_argument("--max-nadir-m", type=float, default=0.01,
                   help="refuse a straight-down model further than this from the solved "
                   "pose anywhere on the marker plane over the pool [m]")
    p.add_argument("-o", "--output", help="ROS 2 parameter file to write (camera.*)")
    p.add_argument("--section", default="/**", help="parameter-file section "
                   "(default: /**, shared by the localization and the simulator)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    return ap


def _print_summary(summary: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(summary))
        return
    for key, value in summary.items():
        if isinstance(value, float):
            value = f"{value:.6g}"
        elif isinstance(value, list) and value and isinstance(value[0], float):
            value = "[" + ", ".join(f"{v:.6g}" for v in value) + "]"
        print(f"{key}: {value}")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``bsr-camera-calibrate``; returns the exit status (0, 1 or 2)."""
    args = _parser().parse_args(argv)
    try:
        summary = _cmd_intrinsics(args) if args.command == "intrinsics" else _cmd_pool(args)
    except CalibrationError as exc:
        print(f"{PROG}: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1
    except (ConfigError, ValueError, OSError, yaml.YAMLError) as exc:
        print(f"{PROG}: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    _print_summary(summary, args.json)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
