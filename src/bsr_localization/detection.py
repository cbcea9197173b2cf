"""Marker detection in the global camera's image and the resulting position/heading fix.

The marker on top of the robot (``marker.*``) is a bright disc of radius ``radius_m`` with a
dark round hole of radius ``hole_radius_m`` whose centre sits ``hole_offset_m`` ahead of the
disc's centre along the robot's x axis (``base_link``). Seen from above the disc gives the
position, the hole the heading, and "one round blob of the right size with one hole" rejects
reflections and clutter.

Pipeline (:func:`detect`, pixel space, no camera needed):

1. mono8 image (bgr8 is converted), fixed threshold ``detection.threshold``;
2. ``cv2.findContours`` with a two-level hierarchy (outer boundaries and their holes);
3. reject outer contours outside ``[min_area_px, max_area_px]``, touching the image border or
   less round than ``min_circularity`` (``4 pi A / P_hull^2``: contour area over the squared
   perimeter of its convex hull, 1 for a disc, lower for elongated or ragged blobs);
4. of the rest, prefer blobs with a hole, then the roundest (:func:`detect_all` lists them
   all, :func:`detect` returns the first).

:func:`fix_from_image` then takes the candidates in that order and maps every point of a
candidate's outer contour through the camera model (undistortion + ray/plane intersection) into
``pool``; the area centroid of the resulting polygon is the position, and the first candidate
whose area on the marker plane matches the marker's (``area_ratio_*``) is the marker. The
hole's centroid, mapped the same way, relative to the disc's gives the yaw.

Because the marker plane is parallel to the image plane, a pinhole camera images the disc as a
circle whose centre is the image of the disc's centre; only the lens distortion bends it, and
taking the centroid *after* undistortion removes that effect. Measured on renders of the
default camera (Table 2's ``K`` and full polynomial, 740 x 500, marker plane 3.2 m below it):
the naive alternative (undistorting the pixel centroid) is off by up to 5.3 mm near the pool's
corners -- half the 1 cm budget -- where the polygon centroid stays within 1.2 mm. Over the
reachable pool (marker centre 0.1 m or more from the walls) the fix error is about 0.4 mm RMS
(1.2 mm max) noise-free and at the renderer's default noise (2 grey levels, 0.6 px blur), and
0.7 mm RMS (1.6 mm max) with 10 grey levels and 1 px blur; the heading error is about 0.015 rad
RMS (below 0.05 rad max noise-free, 0.065 rad with the strong noise). A binary contour's
centroid is good to about 0.1 px, 1 px is 5.8 mm on the marker plane, and the hole's centre is
6.9 px from the disc's.

The covariance of the fix is ``diag(position_std_m^2, position_std_m^2, yaw_std_rad^2)``
(``yaw`` variance :data:`UNKNOWN_VARIANCE` when no hole was found).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from bsr_model.config import ConfigError, Param, validate

from .camera import CameraModel

__all__ = [
    "DETECTION_PARAMS",
    "MARKER_PARAMS",
    "UNKNOWN_VARIANCE",
    "CameraFix",
    "Detection",
    "DetectionSettings",
    "MarkerGeometry",
    "as_mono8",
    "detect",
    "detect_all",
    "fix_from_image",
    "polygon_centroid",
]

#: Variance given to a component the fix does not measure (yaw without a hole) [rad^2].
UNKNOWN_VARIANCE = 1e6

#: Declared marker geometry (shared by the simulator's renderer and the detector).
MARKER_PARAMS: tuple[Param, ...] = (
    Param("marker.radius_m", 0.08, "radius of the bright marker disc [m]", lo=0.005, hi=1.0),
    Param("marker.hole_radius_m", 0.022, "radius of the dark hole in the disc [m]",
          lo=0.001, hi=1.0),
    Param("marker.hole_offset_m", 0.04, "distance of the hole's centre ahead of the disc's "
          "centre along base_link +x [m]", lo=0.0, hi=1.0),
)

#: Declared detector parameters.
DETECTION_PARAMS: tuple[Param, ...] = (
    Param("detection.threshold", 170, "grey level above which a pixel belongs to the marker "
          "[0-255]", kind="int", lo=1, hi=254),
    Param("detection.min_area_px", 150.0, "smallest accepted blob area [px^2]", lo=1.0,
          hi=1e7),
    Param("detection.max_area_px", 20000.0, "largest accepted blob area [px^2]", lo=1.0,
          hi=1e8),
    Param("detection.min_circularity", 0.8, "smallest accepted 4 pi A / P_hull^2 [-]",
          lo=0.0, hi=1.0),
    Param("detection.area_ratio_min", 0.6, "smallest accepted blob area on the marker plane "
          "over the marker's area [-]", lo=0.0, hi=10.0),
    Param("detection.area_ratio_max", 1.5, "largest accepted blob area on the marker plane "
          "over the marker's area [-]", lo=0.0, hi=10.0),
    Param("detection.position_std_m", 0.003, "1-sigma position error of a fix, for its "
          "covariance [m]", lo=1e-6, hi=10.0),
    Param("detection.yaw_std_rad", 0.03, "1-sigma yaw error of a fix, for its covariance "
          "[rad]", lo=1e-6, hi=10.0),
)


def _from_flat(cls: type, specs: tuple[Param, ...], values: Mapping[str, Any], prefix: str,
               where: str) -> Any:
    mine = {k: v for k, v in values.items() if k.startswith(prefix)}
    checked = validate(specs, mine, where=where)
    return cls(**{k.split(".", 1)[1]: v for k, v in checked.items()})


def _check_fields(obj: Any, specs: tuple[Param, ...], prefix: str, where: str) -> None:
    flat = {prefix + f.name: getattr(obj, f.name) for f in fields(obj)}
    checked = validate(specs, flat, where=where)
    for name, value in checked.items():
        object.__setattr__(obj, name.split(".", 1)[1], value)


@dataclass(frozen=True)
class MarkerGeometry:
    """Frozen marker geometry [m] (see the module docstring)."""

    radius_m: float = 0.08
    hole_radius_m: float = 0.022
    hole_offset_m: float = 0.04

    def __post_init__(self) -> None:
        _check_fields(self, MARKER_PARAMS, "marker.", "MarkerGeometry")
        if self.hole_offset_m + self.hole_radius_m > self.radius_m - 0.005:
            raise ConfigError(
                f"parameters 'marker.hole_offset_m' + 'marker.hole_radius_m' = "
                f"{self.hole_offset_m + self.hole_radius_m} must stay 5 mm inside "
                f"'marker.radius_m' = {self.radius_m} (the hole must not cut the rim)"
            )

    @classmethod
    def from_flat(cls, values: Mapping[str, Any], where: str = "") -> MarkerGeometry:
        """Build from dotted names (``marker.*``); other keys are ignored."""
        return _from_flat(cls, MARKER_PARAMS, values, "marker.", where)

    @property
    def area_m2(self) -> float:
        """Area enclosed by the disc's outline [m^2]."""
        return math.pi * self.radius_m**2


@dataclass(frozen=True)
class DetectionSettings:
    """Frozen detector settings (``detection.*``; see :data:`DETECTION_PARAMS`)."""

    threshold: int = 170
    min_area_px: float = 150.0
    max_area_px: float = 20000.0
    min_circularity: float = 0.8
    area_ratio_min: float = 0.6
    area_ratio_max: float = 1.5
    position_std_m: float = 0.003
    yaw_std_rad: float = 0.03

    def __post_init__(self) -> None:
        _check_fields(self, DETECTION_PARAMS, "detection.", "DetectionSettings")
        if self.min_area_px >= self.max_area_px:
            raise ConfigError("parameter 'detection.min_area_px' must be below "
                              "'detection.max_area_px'")
        if self.area_ratio_min >= self.area_ratio_max:
            raise ConfigError("parameter 'detection.area_ratio_min' must be below "
                              "'detection.area_ratio_max'")

    @classmethod
    def from_flat(cls, values: Mapping[str, Any], where: str = "") -> DetectionSettings:
        """Build from dotted names (``detection.*``); other keys are ignored."""
        return _from_flat(cls, DETECTION_PARAMS, values, "detection.", where)

    def replace(self, **changes: Any) -> DetectionSettings:
        """A copy with some fields changed (validated again)."""
        d = asdict(self)
        unknown = set(changes) - set(d)
        if unknown:
            raise ConfigError(f"unknown detection setting(s) {sorted(unknown)}")
        d.update(changes)
        return DetectionSettings(**d)


@dataclass(frozen=True)
class Detection:
    """A marker candidate found in one image (pixel space).

    Attributes
    ----------
    center_px : tuple of float
        Area centroid ``(u, v)`` of the outer contour [px] (distorted image).
    area_px : float
        Area inside the outer contour [px^2].
    circularity : float
        ``4 pi A / P_hull^2`` [-].
    contour_px : ndarray, shape (N, 2), int32
        Outer contour (pixel centres of the boundary pixels, whole pixels as
        ``cv2.findContours`` gives them) [px].
    hole_px : tuple of float or None
        Area centroid of the largest hole [px], if any.
    hole_contour_px : ndarray, shape (M, 2), int32, or None
        Contour of that hole [px].
    candidates : int
        How many blobs passed the checks (1 when unambiguous).
    """

    center_px: tuple[float, float]
    area_px: float
    circularity: float
    contour_px: NDArray
    hole_px: tuple[float, float] | None
    hole_contour_px: NDArray | None
    candidates: int


@dataclass(frozen=True)
class CameraFix:
    """A position (and heading) fix from one frame, in ``pool``.

    Attributes
    ----------
    x, y : float
        Marker centre [m] in ``pool``.
    yaw : float or None
        Heading [rad] in (-pi, pi], CCW from pool +x; ``None`` when not measured.
    covariance : ndarray, shape (3, 3)
        Covariance of ``(x, y, yaw)`` [m^2, m^2, rad^2].
    area_m2 : float
        Blob area on the marker plane [m^2].
    detection : Detection or None
        The pixel-space detection it came from.
    """

    x: float
    y: float
    yaw: float | None
    covariance: NDArray
    area_m2: float = float("nan")
    detection: Detection | None = None


def polygon_centroid(pts: NDArray) -> tuple[float, float, float]:
    """Area centroid and (unsigned) area of a closed polygon given by its vertices (N, 2).

    Returns ``(cx, cy, area)`` in the vertices' units; for fewer than 3 vertices or zero area
    the vertex mean and 0.
    """
    p = np.asarray(pts, dtype=float)
    if p.shape[0] < 3:
        m = p.mean(axis=0)
        return float(m[0]), float(m[1]), 0.0
    # shoelace relative to the first vertex: its two cross products vanish, so only the
    # pairs (1, 2) .. (N-2, N-1) remain (a few numpy calls on ~100 vertices: ~half the time
    # of the cyclic form relative to the mean)
    d = p[1:] - p[0]
    x, y = d[:, 0], d[:, 1]
    xa, xb, ya, yb = x[:-1], x[1:], y[:-1], y[1:]
    cross = xa * yb - xb * ya
    a2 = float(cross.sum())  # twice the signed area
    if abs(a2) < 2e-300:
        m = p.mean(axis=0)
        return float(m[0]), float(m[1]), 0.0
    cx = float((xa + xb) @ cross) / (3.0 * a2)
    cy = float((ya + yb) @ cross) / (3.0 * a2)
    return cx + float(p[0, 0]), cy + float(p[0, 1]), 0.5 * abs(a2)


def _contour_centroid(contour: NDArray) -> tuple[float, float]:
    """Area centroid [px] of an OpenCV integer contour (N, 1, 2), by ``cv2.moments`` (the
    same Green's-theorem polygon moments as :func:`polygon_centroid`, exact for integer
    vertices up to the final division); the vertex mean for a zero-area contour."""
    mo = cv2.moments(contour)
    if abs(mo["m00"]) < 1e-300:
        m = contour.reshape(-1, 2).mean(axis=0)
        return float(m[0]), float(m[1])
    return mo["m10"] / mo["m00"], mo["m01"] / mo["m00"]


def as_mono8(image: NDArray) -> NDArray:
    """Return a mono8 view of ``image`` (H, W) uint8, converting bgr8 (H, W, 3).

    Raises
    ------
    ValueError
        For any other dtype or shape.
    """
    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise ValueError(f"image must be uint8 (mono8 or bgr8), got dtype {img.dtype}")
    if img.ndim == 2:
        return img
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.ndim == 3 and img.shape[2] == 1:
        return img[:, :, 0]
    raise ValueError(f"image must have shape (H, W) or (H, W, 3), got {img.shape}")


def _window(shape: tuple[int, ...], roi: tuple[int, int, int, int] | None
            ) -> tuple[int, int, int, int]:
    h, w = shape[:2]
    if roi is None:
        return 0, 0, w, h
    u0, v0, u1, v1 = (int(v) for v in roi)
    u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, w), min(v1, h)
    if u1 - u0 < 3 or v1 - v0 < 3:
        raise ValueError(f"search window {roi} leaves less than 3x3 px of the {w}x{h} image")
    return u0, v0, u1, v1


def detect_all(image: NDArray, settings: DetectionSettings | None = None,
               roi: tuple[int, int, int, int] | None = None) -> list[Detection]:
    """All blobs that pass the pixel-space checks, best first (with a hole, then roundest).

    Parameters
    ----------
    image : ndarray
        mono8 ``(H, W)`` or bgr8 ``(H, W, 3)`` uint8.
    settings : DetectionSettings, optional
        Defaults to ``DetectionSettings()``.
    roi : tuple of int, optional
        Search window ``(u0, v0, u1, v1)`` [px] (columns ``u0 <= u < u1``, rows ``v0 <= v <
        v1``, clipped to the image); the whole image if None. Blobs touching the window's
        edge are refused, as blobs touching the image's edge are: a blob inside the window
        gives exactly the contour (in image pixels) it has in the whole image.

    Returns
    -------
    list of Detection
        Possibly empty; ``candidates`` of each is the list's length.
    """
    s = settings or DetectionSettings()
    gray = as_mono8(image)
    u0, v0, u1, v1 = _window(gray.shape, roi)
    _, binary = cv2.threshold(gray[v0:v1, u0:u1], s.threshold, 255, cv2.THRESH_BINARY)
    contours, hierarchy = cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE,
                                           offset=(u0, v0))
    if hierarchy is None:
        return []
    hier = hierarchy[0]
    found: list[tuple[tuple[int, float], Detection]] = []
    for i, c in enumerate(contours):
        if hier[i][3] != -1:  # a hole; handled with its parent
            continue
        area = cv2.contourArea(c)
        if not (s.min_area_px <= area <= s.max_area_px):
            continue
        pts = c.reshape(-1, 2)
        if pts[:, 0].min() <= u0 or pts[:, 1].min() <= v0 or pts[:, 0].max() >= u1 - 1 \
                or pts[:, 1].max() >= v1 - 1:
            continue
        hull_perimeter = cv2.arcLength(cv2.convexHull(c), True)
        circ = 4.0 * math.pi * area / hull_perimeter**2 if hull_perimeter > 0 else 0.0
        if circ < s.min_circularity:
            continue
        # largest hole among the children
        hole, hole_area = None, 0.0
        j = hier[i][2]
        while j != -1:
            ha = cv2.contourArea(contours[j])
            if ha > hole_area:
                hole, hole_area = contours[j], ha
            j = hier[j][0]
        ux, uy = _contour_centroid(c)
        # integer vertices: CameraModel.pixel_to_pool looks them up without a check each
        hole_pts = hole.reshape(-1, 2) if hole is not None else None
        hole_c = _contour_centroid(hole) if hole is not None else None
        det = Detection((ux, uy), float(area), float(circ), pts, hole_c, hole_pts, 0)
        found.append(((1 if hole is not None else 0, circ), det))
    found.sort(key=lambda kd: kd[0], reverse=True)
    n = len(found)
    return [Detection(d.center_px, d.area_px, d.circularity, d.contour_px, d.hole_px,
                      d.hole_contour_px, n) for _, d in found]


def detect(image: NDArray, settings: DetectionSettings | None = None) -> Detection | None:
    """The best marker candidate in a top-down image (pixel-space checks only).

    Parameters
    ----------
    image : ndarray
        mono8 ``(H, W)`` or bgr8 ``(H, W, 3)`` uint8.
    settings : DetectionSettings, optional
        Defaults to ``DetectionSettings()``.

    Returns
    -------
    Detection or None
        ``None`` if no blob passes the checks.
    """
    found = detect_all(image, settings)
    return found[0] if found else None


def fix_from_image(image: NDArray, camera: CameraModel,
                   settings: DetectionSettings | None = None,
                   marker: MarkerGeometry | None = None,
                   plane_z: float | None = None,
                   roi: tuple[int, int, int, int] | None = None) -> CameraFix | None:
    """Detect the marker and return its position (and heading) in ``pool``.

    Parameters
    ----------
    image : ndarray
        mono8 or bgr8 image of the size the camera model expects.
    camera : CameraModel
        The camera that took it.
    settings : DetectionSettings, optional
        Detector settings.
    marker : MarkerGeometry, optional
        Marker geometry.
    plane_z : float, optional
        Marker plane height [m]; default ``camera.settings.marker_height_m``.
    roi : tuple of int, optional
        Search window ``(u0, v0, u1, v1)`` [px] tried first (see :func:`detect_all`), e.g.
        around the predicted marker; the whole image is searched when nothing in it makes
        a fix. With one marker in view the fix is the same as without a window.

    Returns
    -------
    CameraFix or None
        ``None`` when no plausible marker is in the image (missed detection).

    Raises
    ------
    ValueError
        If the image is not mono8/bgr8 or its size differs from the camera's.
    """
    s = settings or DetectionSettings()
    m = marker or MarkerGeometry()
    gray = as_mono8(image)
    if gray.shape != (camera.height, camera.width):
        raise ValueError(f"image is {gray.shape[1]}x{gray.shape[0]} px but the camera model "
                         f"expects {camera.width}x{camera.height}")
    if roi is not None:
        for det in detect_all(gray, s, roi):
            fix = _fix_from_detection(det, camera, s, m, plane_z)
            if fix is not None:
                return fix
    for det in detect_all(gray, s):
        fix = _fix_from_detection(det, camera, s, m, plane_z)
        if fix is not None:
            return fix
    return None


def _fix_from_detection(det: Detection, camera: CameraModel, s: DetectionSettings,
                        m: MarkerGeometry, plane_z: float | None) -> CameraFix | None:
    n_outer = det.contour_px.shape[0]
    both = (det.contour_px if det.hole_contour_px is None
            else np.vstack([det.contour_px, det.hole_contour_px]))
    mapped = camera.pixel_to_pool(both, plane_z)  # one call for outline and hole
    outer = mapped[:n_outer]
    if not np.all(np.isfinite(outer)):
        return None
    x, y, area = polygon_centroid(outer)
    ratio = area / m.area_m2
    if not (s.area_ratio_min <= ratio <= s.area_ratio_max):
        return None
    yaw = None
    if det.hole_contour_px is not None:
        hole = mapped[n_outer:]
        if np.all(np.isfinite(hole)):
            hx, hy, _ = polygon_centroid(hole)
            dist = math.hypot(hx - x, hy - y)
            if 0.5 * m.hole_offset_m <= dist <= 1.5 * m.hole_offset_m:
                yaw = math.atan2(hy - y, hx - x)
    cov = np.diag([s.position_std_m**2, s.position_std_m**2,
                   s.yaw_std_rad**2 if yaw is not None else UNKNOWN_VARIANCE])
    return CameraFix(x, y, yaw, cov, area, det)
