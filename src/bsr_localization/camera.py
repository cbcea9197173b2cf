"""The global top-down camera: intrinsics, ``plumb_bob`` distortion and the pool-plane mapping.

Geometry
--------
The camera hangs ``camera.height_m`` (3.6 m: 2.6 m above the rim, paper Sec. 5.1) above the
pool floor and looks
straight down. Its optical axis meets the floor at ``camera.position_m`` = (X_c, Y_c) in the
``pool`` frame (origin at a floor corner, x along the 3.5 m length, y across the 2.5 m width,
z up). With ``camera.yaw_rad`` = psi the camera axes, written in ``pool``, are::

    x_cam = ( cos psi,  sin psi,  0)    (image u, to the right)
    y_cam = ( sin psi, -cos psi,  0)    (image v, downwards)
    z_cam = ( 0,        0,       -1)    (optical axis, down)

so with psi = 0 the image reads like a map: pool +x to the right, pool +y up. A pool point
``P`` has camera coordinates ``R_cw (P - C)`` with ``C = (X_c, Y_c, height_m)``; the marker on
the robot lies in the horizontal plane ``z = camera.marker_height_m`` (default 0.4 m above the
pool floor, i.e. 3.2 m from the camera).

Intrinsics (paper Table 2, printed there transposed as MATLAB does)::

    K = [[551.746, 0.238, 370.092],
         [0,     550.579, 220.353],
         [0,       0,       1    ]]

OpenCV's ``projectPoints``/``undistortPoints`` ignore ``K[0, 1]`` (skew); it is applied here
explicitly (``u = u_cv + skew * y_d``, with ``y_d = (v - cy)/fy`` the distorted normalized
ordinate) so that ``K`` is honoured exactly in both directions.

Image size and placement (defaults: the whole of Table 2)
--------------------------------------------------------
The paper's camera hangs "2.6 m above the ground" (Sec. 5.1). The lab's pool is 1 m deep and
sunk into the floor, so the camera is 2.6 m above the room floor, which is the pool's rim, and
``camera.height_m`` = 3.6 m above the pool floor (the ``pool`` frame's z = 0). The marker plane
defaults to 0.4 m above the pool floor, i.e. 3.2 m from the camera. There the pool spans
3.5/3.2 = 1.09 by 2.5/3.2 = 0.78 in normalized coordinates, 604 x 430 px at f = 551 px, and
with the optical axis over (1.75, 1.35) m it fills a 740 x 500 image, whose width is twice
Table 2's cx (the image size Table 2's principal point points to): x = 0 near u = 26,
x = 3.5 m near u = 712, y = 2.5 m near v = 6 and y = 0 near v = 485 (Table 2's radial terms
stretch the corners outward by up to 15 % at the normalized radius 0.7 of the far corner).
So the defaults are Table 2's ``K`` *and* its full ``plumb_bob`` distortion ``(k1, k2, p1, p2,
k3) = (0.103, -1.330, 1.223e-4, -0.002, 3.596)``, used inside the field it was calibrated on.

The radial polynomial is monotone for every radius (``d r_d / d r >= 0.98``, minimum near
r = 0.39), so it is invertible, but it is a fit: it magnifies by 1.15 at r = 0.7 and by 15 at
r = 1.3, with a local slope of about 100 there. :class:`CameraSettings` checks that the radial
polynomial is monotone over the whole configured image, so an unusable calibration is refused
at start-up; a closer camera that must see the whole pool needs a wider-angle calibration.
One pixel is about 5.8 mm at 3.2 m.

Refraction at the water surface is not modelled (the sim renders through air). For a real
camera the paraxial part of it is absorbed by calibrating ``marker_height_m`` as the apparent
marker height.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from numpy.typing import ArrayLike, NDArray

from bsr_model.config import ConfigError, Param, load_ros_params, validate

__all__ = [
    "CAMERA_PARAMS",
    "DEFAULT_DISTORTION",
    "POOL_DEPTH_M",
    "POOL_LENGTH_M",
    "POOL_WIDTH_M",
    "TABLE2_DISTORTION",
    "CameraModel",
    "CameraSettings",
    "load_calibration_yaml",
]

POOL_LENGTH_M = 3.5  #: pool extent along ``pool`` x [m]
POOL_WIDTH_M = 2.5  #: pool extent along ``pool`` y [m]
POOL_DEPTH_M = 1.0  #: pool wall height above the floor [m]

#: Paper Table 2 distortion in OpenCV order (k1, k2, p1, p2, k3).
TABLE2_DISTORTION: tuple[float, ...] = (0.103, -1.330, 1.223e-4, -0.002, 3.596)
#: Default: the whole of Table 2's distortion (see the module docstring).
DEFAULT_DISTORTION: tuple[float, ...] = TABLE2_DISTORTION

#: Declared camera parameters (flat ROS names).
CAMERA_PARAMS: tuple[Param, ...] = (
    Param("camera.fx", 551.746, "focal length fx [px] (Table 2)", lo=1.0, hi=1e5),
    Param("camera.fy", 550.579, "focal length fy [px] (Table 2)", lo=1.0, hi=1e5),
    Param("camera.cx", 370.092, "principal point cx [px] (Table 2)", lo=-1e5, hi=1e5),
    Param("camera.cy", 220.353, "principal point cy [px] (Table 2)", lo=-1e5, hi=1e5),
    Param("camera.skew", 0.238, "skew K[0,1] [px] (Table 2)", lo=-1e4, hi=1e4),
    Param("camera.distortion", list(DEFAULT_DISTORTION),
          "plumb_bob distortion (k1, k2, p1, p2, k3), OpenCV order [-]; Table 2's is "
          "(0.103, -1.330, 1.223e-4, -0.002, 3.596)", kind="float_list", length=5,
          lo=-1e3, hi=1e3),
    Param("camera.image_width", 740, "image width [px]", kind="int", lo=16, hi=16384),
    Param("camera.image_height", 500, "image height [px]", kind="int", lo=16, hi=16384),
    Param("camera.position_m", [1.75, 1.35], "(x, y) of the optical axis' foot point on the "
          "pool floor, in pool [m]", kind="float_list", length=2, lo=-20.0, hi=20.0),
    Param("camera.height_m", 3.6, "height of the camera centre above the pool floor [m] "
          "(2.6 m above the rim of the 1 m deep, in-ground pool)",
          lo=0.05, hi=50.0),
    Param("camera.marker_height_m", 0.4, "height of the robot's marker plane above the pool "
          "floor [m]", lo=-5.0, hi=50.0),
    Param("camera.yaw_rad", 0.0, "rotation of the image u axis from pool +x about the "
          "(downward) optical axis, counter-clockwise seen from above [rad]",
          lo=-math.pi, hi=math.pi),
)

_FIELD_OF = {p.name: p.name.split(".", 1)[1] for p in CAMERA_PARAMS}
_NAME_OF = {v: k for k, v in _FIELD_OF.items()}

#: cv2.undistortPoints criteria: its default stops after 5 iterations, which leaves errors of
#: 0.1 (normalized) near r = 0.7 with Table 2's polynomial.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 300, 1e-12)


def _radial_check(k1: float, k2: float, k3: float, rd_max: float) -> str | None:
    """Return why ``r -> r (1 + k1 r^2 + k2 r^4 + k3 r^6)`` is not invertible up to ``rd_max``.

    ``None`` when the polynomial increases strictly from r = 0 until it passes ``rd_max``.
    """
    r = np.linspace(0.0, 10.0, 100001)
    s = r * r
    g = r * (1.0 + k1 * s + k2 * s * s + k3 * s**3)
    dg = 1.0 + 3.0 * k1 * s + 5.0 * k2 * s * s + 7.0 * k3 * s**3
    reach = np.nonzero(g >= rd_max)[0]
    end = reach[0] if reach.size else r.size
    bad = np.nonzero(dg[: end + 1] <= 0.0)[0]
    if bad.size:
        return (f"the radial distortion r_d(r) stops increasing at normalized radius "
                f"r = {r[bad[0]]:.3f} (r_d = {g[bad[0]]:.3f}) but the image reaches "
                f"r_d = {rd_max:.3f}: it cannot be inverted over the image")
    if not reach.size:
        return (f"the radial distortion never reaches the image corner's normalized radius "
                f"r_d = {rd_max:.3f} for r <= 10")
    return None


@dataclass(frozen=True)
class CameraSettings:
    """Frozen, validated camera settings (see the module docstring for frames and defaults).

    Attributes
    ----------
    fx, fy : float
        Focal lengths [px].
    cx, cy : float
        Principal point [px].
    skew : float
        ``K[0, 1]`` [px].
    distortion : tuple of 5 float
        ``(k1, k2, p1, p2, k3)``, ``plumb_bob``.
    image_width, image_height : int
        Image size [px].
    position_m : tuple of 2 float
        Optical axis foot point (x, y) in ``pool`` [m].
    height_m : float
        Camera centre above the pool floor [m].
    marker_height_m : float
        Marker plane above the pool floor [m]; must be below the camera.
    yaw_rad : float
        Image u axis from pool +x, CCW seen from above [rad].
    """

    fx: float = 551.746
    fy: float = 550.579
    cx: float = 370.092
    cy: float = 220.353
    skew: float = 0.238
    distortion: tuple[float, ...] = DEFAULT_DISTORTION
    image_width: int = 740
    image_height: int = 500
    position_m: tuple[float, ...] = (1.75, 1.35)
    height_m: float = 3.6
    marker_height_m: float = 0.4
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        checked = validate(CAMERA_PARAMS, self.to_flat(), where="CameraSettings")
        for name, value in checked.items():
            object.__setattr__(self, _FIELD_OF[name], value)
        if self.marker_height_m >= self.height_m - 0.05:
            raise ConfigError(
                f"parameter 'camera.marker_height_m' = {self.marker_height_m} must be at least "
                f"0.05 m below 'camera.height_m' = {self.height_m}"
            )
        k1, k2, _, _, k3 = self.distortion
        corners = np.array([[0.0, 0.0], [self.image_width, 0.0], [0.0, self.image_height],
                            [self.image_width, self.image_height]])
        yd = (corners[:, 1] - self.cy) / self.fy
        xd = (corners[:, 0] - self.cx - self.skew * yd) / self.fx
        why = _radial_check(k1, k2, k3, float(np.max(np.hypot(xd, yd))) * 1.02)
        if why is not None:
            raise ConfigError(f"parameter 'camera.distortion' = {list(self.distortion)}: {why}")

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_flat(cls, values: Mapping[str, Any], where: str = "") -> CameraSettings:
        """Build from dotted names (``camera.fx``, ...); keys outside ``camera.`` are ignored."""
        mine = {k: v for k, v in values.items() if k.startswith("camera.")}
        checked = validate(CAMERA_PARAMS, mine, where=where)
        return cls(**{_FIELD_OF[k]: v for k, v in checked.items()})

    @classmethod
    def from_yaml(cls, path: str | Path, node_name: str | None = None) -> CameraSettings:
        """Load from a ROS 2 parameter file (``/**`` plus the ``node_name`` section)."""
        return cls.from_flat(load_ros_params(path, node_name), where=str(path))

    @classmethod
    def from_calibration_yaml(cls, path: str | Path,
                              base: CameraSettings | None = None) -> CameraSettings:
        """Intrinsics and image size from a ROS camera calibration file, placement from ``base``.

        See :func:`load_calibration_yaml` for the format.
        """
        return (base or cls()).replace_flat(load_calibration_yaml(path), where=str(path))

    @classmethod
    def from_camera_info(cls, info: Mapping[str, Any] | Any,
                         base: CameraSettings | None = None) -> CameraSettings:
        """Intrinsics and size from a ``sensor_msgs/CameraInfo`` (message or dict of its fields).

        The placement (position, heights, yaw) is not in the message; it comes from ``base``.
        """
        def get(name: str) -> Any:
            if isinstance(info, Mapping):
                if name not in info:
                    raise ConfigError(f"camera info lacks field '{name}'")
                return info[name]
            if not hasattr(info, name):
                raise ConfigError(f"camera info lacks field '{name}'")
            return getattr(info, name)

        model = get("distortion_model")
        if model != "plumb_bob":
            raise ConfigError(f"camera info distortion_model must be 'plumb_bob', got {model!r}")
        k = [float(v) for v in get("k")]
        if len(k) != 9:
            raise ConfigError(f"camera info 'k' must have 9 elements, got {len(k)}")
        d = [float(v) for v in get("d")]
        if len(d) == 4:
            d.append(0.0)
        if len(d) != 5:
            raise ConfigError(f"camera info 'd' must have 5 elements for plumb_bob, got {len(d)}")
        if abs(k[3]) > 1e-9 or abs(k[6]) > 1e-9 or abs(k[7]) > 1e-9 or abs(k[8] - 1.0) > 1e-9:
            raise ConfigError(f"camera info 'k' is not an upper-triangular camera matrix: {k}")
        flat = {"camera.fx": k[0], "camera.skew": k[1], "camera.cx": k[2], "camera.fy": k[4],
                "camera.cy": k[5], "camera.distortion": d,
                "camera.image_width": int(get("width")), "camera.image_height": int(get("height"))}
        return (base or cls()).replace_flat(flat, where="camera info")

    # ------------------------------------------------------------------ conversion
    def to_flat(self) -> dict[str, Any]:
        """The settings as dotted ROS parameter names (lists for vectors)."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[_NAME_OF[f.name]] = list(v) if isinstance(v, tuple) else v
        return out

    def replace(self, **changes: Any) -> CameraSettings:
        """A copy with some fields changed (validated again)."""
        d = asdict(self)
        unknown = set(changes) - set(d)
        if unknown:
            raise ConfigError(f"unknown camera setting(s) {sorted(unknown)}")
        d.update(changes)
        return CameraSettings(**d)

    def replace_flat(self, values: Mapping[str, Any], where: str = "") -> CameraSettings:
        """A copy with some dotted ``camera.*`` values changed (validated again)."""
        flat = self.to_flat()
        for key in values:
            if key not in flat:
                raise ConfigError(f"{where + ': ' if where else ''}unknown parameter '{key}'")
        flat.update(values)
        return CameraSettings.from_flat(flat, where=where)


def load_calibration_yaml(path: str | Path) -> dict[str, Any]:
    """Read a ROS ``camera_calibration`` / ``camera_info_manager`` YAML file.

    Expected keys: ``image_width``, ``image_height``, ``camera_matrix: {data: [9]}``,
    ``distortion_model: plumb_bob``, ``distortion_coefficients: {data: [5]}``
    (``rectification_matrix``, ``projection_matrix`` and ``camera_name`` are ignored).

    Returns
    -------
    dict
        ``camera.fx``, ``camera.fy``, ``camera.cx``, ``camera.cy``, ``camera.skew``,
        ``camera.distortion``, ``camera.image_width``, ``camera.image_height``.

    Raises
    ------
    ConfigError
        Missing file, bad YAML, missing key or wrong sizes, naming the key.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"calibration file '{path}' does not exist")
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"calibration file '{path}' is not valid YAML: {exc}") from exc
    if not isinstance(doc, Mapping):
        raise ConfigError(f"calibration file '{path}' must be a mapping")

    def need(key: str) -> Any:
        if key not in doc:
            raise ConfigError(f"calibration file '{path}' lacks '{key}'")
        return doc[key]

    def matrix(key: str, sizes: tuple[int, ...]) -> list[float]:
        block = need(key)
        data = block.get("data") if isinstance(block, Mapping) else None
        if not isinstance(data, list) or len(data) not in sizes:
            raise ConfigError(f"calibration file '{path}': '{key}.data' must be a list of "
                              f"{' or '.join(map(str, sizes))} numbers")
        try:
            return [float(v) for v in data]
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"calibration file '{path}': '{key}.data' must hold numbers") \
                from exc

    model = doc.get("distortion_model", "plumb_bob")
    if model != "plumb_bob":
        raise ConfigError(f"calibration file '{path}': distortion_model must be 'plumb_bob', "
                          f"got {model!r}")
    k = matrix("camera_matrix", (9,))
    d = matrix("distortion_coefficients", (4, 5))
    if len(d) == 4:
        d.append(0.0)
    return {
        "camera.fx": k[0], "camera.skew": k[1], "camera.cx": k[2],
        "camera.fy": k[4], "camera.cy": k[5], "camera.distortion": d,
        "camera.image_width": need("image_width"), "camera.image_height": need("image_height"),
    }


class CameraModel:
    """Projection between the ``pool`` frame and distorted pixels of the global camera.

    Parameters
    ----------
    settings : CameraSettings, optional
        Defaults to ``CameraSettings()``.
    """

    def __init__(self, settings: CameraSettings | None = None) -> None:
        s = settings or CameraSettings()
        self.settings = s
        #: Full camera matrix (with skew), as published in CameraInfo.
        self.K = np.array([[s.fx, s.skew, s.cx], [0.0, s.fy, s.cy], [0.0, 0.0, 1.0]])
        self._K_cv = np.array([[s.fx, 0.0, s.cx], [0.0, s.fy, s.cy], [0.0, 0.0, 1.0]])
        self.dist = np.array(s.distortion, dtype=float)
        c, sn = math.cos(s.yaw_rad), math.sin(s.yaw_rad)
        #: Camera axes in pool (columns): ``p_pool = R_wc p_cam + C``.
        self.R_wc = np.array([[c, sn, 0.0], [sn, -c, 0.0], [0.0, 0.0, -1.0]])
        self.R_cw = self.R_wc.T
        #: Camera centre in pool [m].
        self.center = np.array([s.position_m[0], s.position_m[1], s.height_m])
        self._rvec, _ = cv2.Rodrigues(self.R_cw)
        self._pixel_table: NDArray | None = None  # see tabulate_pixels
        self._ray_table: NDArray | None = None
        self._table_limit = np.zeros(2, dtype=np.intp)
        self._R_cw_rows = self.R_cw.tolist()  # plain floats for project_point
        self._center_f = self.center.tolist()
        self._dist_f = self.dist.tolist()
        self._tvec = -self.R_cw @ self.center
        # for normalized_to_pixels: radial coefficients, K's upper 2x2 times the tangential
        # terms' coefficients (on x^2, y^2, x y, r2), K's centre
        k1, k2, p1, p2, k3 = self._dist_f
        self._radial = np.array([k1, k2, k3])
        self._K2 = np.array([[s.fx, s.skew], [0.0, s.fy]])
        self._K2P = self._K2 @ np.array([[2.0 * p2, 0.0, 2.0 * p1, p2],
                                         [0.0, 2.0 * p1, 2.0 * p2, p1]])
        self._c2 = np.array([[s.cx], [s.cy]])

    @property
    def width(self) -> int:
        """Image width [px]."""
        return self.settings.image_width

    @property
    def height(self) -> int:
        """Image height [px]."""
        return self.settings.image_height

    # ------------------------------------------------------------------ forward
    def project(self, points_pool: ArrayLike) -> NDArray:
        """Distorted pixel coordinates of points given in ``pool``.

        Parameters
        ----------
        points_pool : array_like, shape (N, 3) or (3,)
            Points [m] in ``pool``.

        Returns
        -------
        ndarray, shape (N, 2)
            ``(u, v)`` [px] (u right, v down, origin at the top-left pixel's centre, OpenCV's
            convention). Rows of points not in front of the camera are NaN.
        """
        P = self._points(points_pool, 3, "points_pool")
        pc = (P - self.center) @ self.R_cw.T
        out = np.full((P.shape[0], 2), np.nan)
        front = pc[:, 2] > 1e-9
        if np.any(front):
            px, _ = cv2.projectPoints(P[front].reshape(-1, 1, 3), self._rvec, self._tvec,
                                      self._K_cv, self.dist)
            px = px.reshape(-1, 2)
            yd = (px[:, 1] - self.settings.cy) / self.settings.fy
            px[:, 0] += self.settings.skew * yd
            out[front] = px
        return out

    def project_point(self, x: float, y: float, z: float) -> tuple[float, float]:
        """Distorted pixel ``(u, v)`` of one point ``(x, y, z)`` [m] in ``pool``.

        The same model as :meth:`project` (pinhole, ``plumb_bob`` distortion, skew) in plain
        floats, about ten times faster for a single point (``cv2.projectPoints``'s call
        overhead dominates there): for the localization's per-frame search window. NaN when
        the point is not in front of the camera.
        """
        R, c = self._R_cw_rows, self._center_f
        d = (float(x) - c[0], float(y) - c[1], float(z) - c[2])
        pc = [r[0] * d[0] + r[1] * d[1] + r[2] * d[2] for r in R]
        if not pc[2] > 1e-9:
            return math.nan, math.nan
        xn, yn = pc[0] / pc[2], pc[1] / pc[2]
        k1, k2, p1, p2, k3 = self._dist_f
        r2 = xn * xn + yn * yn
        f = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = xn * f + 2.0 * p1 * xn * yn + p2 * (r2 + 2.0 * xn * xn)
        yd = yn * f + p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xn * yn
        st = self.settings
        return st.fx * xd + st.skew * yd + st.cx, st.fy * yd + st.cy

    def normalized_to_pixels(self, xy: NDArray) -> NDArray:
        """Distorted pixels of ideal normalized camera coordinates, vectorized, unchecked.

        The model of :meth:`project` after the pinhole division (``plumb_bob`` distortion,
        then ``K`` with skew) in a dozen whole-array numpy operations: for a few hundred
        points per call, where the call overhead of ``cv2.projectPoints`` (and the Jacobian
        it always computes) would dominate, e.g. the renderer's outlines. Agrees with
        :meth:`project` to rounding (~1e-11 px over the pool; ``cv2.projectPoints`` goes
        through a Rodrigues vector). Not validated: non-finite inputs give non-finite
        pixels.

        Parameters
        ----------
        xy : ndarray, shape (2, N), float64
            Rows ``X/Z`` and ``Y/Z`` of points ``(X, Y, Z)`` in the camera frame, ``Z`` > 0
            along the optical axis (rows, not the ``(N, 2)`` of the other methods: each row
            is contiguous).

        Returns
        -------
        ndarray, shape (2, N)
            Rows ``u`` and ``v`` [px] (u right, v down, origin at the top-left pixel's
            centre).
        """
        # with r2 = x^2 + y^2 and the radial factor f = 1 + k1 r2 + k2 r2^2 + k3 r2^3,
        # (u, v) = K2 (f (x, y) + t) + (cx, cy), the tangential term
        # t = (2 p1 x y + p2 (r2 + 2 x^2), p1 (r2 + 2 y^2) + 2 p2 x y) linear in
        # q = (x^2, y^2, x y, r2) and K2 = [[fx, skew], [0, fy]]: K2 t = (K2 P) q
        q = np.empty((6, xy.shape[1]))  # x^2, y^2, x y, r2, r2^2, r2^3
        np.multiply(xy, xy, out=q[:2])
        np.multiply(xy[0], xy[1], out=q[2])
        np.add(q[0], q[1], out=q[3])
        np.multiply(q[3], q[3], out=q[4])
        np.multiply(q[4], q[3], out=q[5])
        a = self._K2 @ xy
        out = a * (self._radial @ q[3:])  # (f - 1) K2 (x, y)
        out += a
        out += self._K2P @ q[:4]
        out += self._c2
        return out

    def distort_normalized(self, xy: ArrayLike) -> NDArray:
        """Apply the ``plumb_bob`` model to ideal normalized coordinates, shape (N, 2)."""
        xy = self._points(xy, 2, "xy")
        return self._distort(xy[:, 0], xy[:, 1])[0]

    def _distort(self, x: NDArray, y: NDArray, jac: bool = False
                 ) -> tuple[NDArray, NDArray | None]:
        k1, k2, p1, p2, k3 = self.dist
        r2 = x * x + y * y
        f = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * f + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * f + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        if not jac:
            return np.column_stack([xd, yd]), None
        fp = 2.0 * k1 + r2 * (4.0 * k2 + 6.0 * k3 * r2)  # (df/dr2) * 2
        J = np.empty((x.size, 2, 2))
        J[:, 0, 0] = f + fp * x * x + 2.0 * p1 * y + 6.0 * p2 * x
        J[:, 0, 1] = fp * x * y + 2.0 * p1 * x + 2.0 * p2 * y
        J[:, 1, 0] = fp * x * y + 2.0 * p1 * x + 2.0 * p2 * y
        J[:, 1, 1] = f + fp * y * y + 6.0 * p1 * y + 2.0 * p2 * x
        return np.column_stack([xd, yd]), J

    # ------------------------------------------------------------------ inverse
    def undistort_normalized(self, pixels: ArrayLike) -> NDArray:
        """Ideal (undistorted) normalized coordinates ``(x/z, y/z)`` of distorted pixels.

        ``cv2.undistortPoints`` with tight criteria gives the start, three Newton steps on the
        exact distortion model polish it; rows that do not converge to 1e-9 are NaN. After
        :meth:`tabulate_pixels`, whole pixels inside the image are looked up.

        Parameters
        ----------
        pixels : array_like, shape (N, 2)
            Distorted ``(u, v)`` [px].

        Returns
        -------
        ndarray, shape (N, 2)
        """
        at = self._table_index(pixels)
        if at is not None:
            return self._pixel_table[at]  # type: ignore[index]
        return self._undistort_exact(self._points(pixels, 2, "pixels"))

    def _table_index(self, pixels: ArrayLike) -> tuple[NDArray, NDArray] | None:
        """``(rows, columns)`` into the pixel tables if every pixel is a whole pixel of the
        image and the tables exist, else None."""
        if self._pixel_table is None:
            return None
        if isinstance(pixels, np.ndarray) and pixels.dtype.kind in "iu" and pixels.ndim == 2 \
                and pixels.shape[1] == 2 and pixels.shape[0] > 0:
            # integer pixels (contour vertices): whole and finite by type, bounds to check
            if pixels.min() < 0 or not (pixels < self._table_limit).all():
                return None
            return pixels[:, 1], pixels[:, 0]
        px = np.asarray(pixels, dtype=float)
        if px.ndim != 2 or px.shape[1] != 2 or px.shape[0] == 0 or not np.isfinite(px).all():
            return None  # (the solve names what is wrong with non-finite pixels)
        ip = px.astype(np.intp)
        if not (ip == px).all() or ip.min() < 0 or not (ip < self._table_limit).all():
            return None
        return ip[:, 1], ip[:, 0]

    def tabulate_pixels(self) -> None:
        """Tabulate :meth:`undistort_normalized` at every whole pixel of the image.

        Contour vertices from ``cv2.findContours`` are whole pixels; with the table their
        undistortion (and :meth:`pixel_to_pool`) is a lookup instead of an iterative solve
        (about 10 us against 250 us for a marker's ~100 vertices on this project's 2-core
        machine). The table holds the same solution to within ~1e-13 in normalized
        coordinates (the solve's last Newton step is taken for a batch at a time). Building
        it takes about 0.5 s and ``40 * width * height`` bytes (15 MB at 740 x 500: the
        normalized coordinates and the viewing rays); other pixels are solved as before.
        """
        h, w = self.height, self.width
        u = np.arange(w, dtype=float)
        table = np.empty((h, w, 2))
        rays = np.empty((h, w, 3))  # viewing rays in pool axes, as pixel_to_pool forms them
        for v in range(h):
            table[v] = self._undistort_exact(np.column_stack([u, np.full(w, float(v))]))
            rays[v] = np.column_stack([table[v], np.ones(w)]) @ self.R_wc.T
        table.setflags(write=False)
        rays.setflags(write=False)
        self._pixel_table, self._ray_table = table, rays
        self._table_limit = np.array([w, h])

    def _undistort_exact(self, px: NDArray) -> NDArray:
        px = px.copy()
        s = self.settings
        yd = (px[:, 1] - s.cy) / s.fy
        px[:, 0] -= s.skew * yd
        target = np.column_stack([(px[:, 0] - s.cx) / s.fx, yd])
        guess = cv2.undistortPoints(px.reshape(-1, 1, 2), self._K_cv, self.dist, None, None,
                                    None, _UNDISTORT_CRITERIA).reshape(-1, 2)
        xy = guess.astype(float)
        d, _ = self._distort(xy[:, 0], xy[:, 1])
        for _ in range(3):  # Newton (2x2 systems by Cramer's rule) until converged
            res = d - target
            if np.max(np.abs(res), initial=0.0) <= 1e-13:
                break
            _, J = self._distort(xy[:, 0], xy[:, 1], jac=True)
            det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
            ok = np.abs(det) > 1e-12
            inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
            xy[:, 0] -= (J[:, 1, 1] * res[:, 0] - J[:, 0, 1] * res[:, 1]) * inv
            xy[:, 1] -= (J[:, 0, 0] * res[:, 1] - J[:, 1, 0] * res[:, 0]) * inv
            d, _ = self._distort(xy[:, 0], xy[:, 1])
        bad = ~(np.max(np.abs(d - target), axis=1) <= 1e-9)
        xy[bad] = np.nan
        return xy

    def pixel_to_pool(self, pixels: ArrayLike, plane_z: float | None = None) -> NDArray:
        """Intersect the viewing rays of distorted pixels with a horizontal plane.

        Parameters
        ----------
        pixels : array_like, shape (N, 2)
            Distorted ``(u, v)`` [px].
        plane_z : float, optional
            Plane height above the pool floor [m]; default ``camera.marker_height_m``.

        Returns
        -------
        ndarray, shape (N, 2)
            ``(x, y)`` [m] in ``pool``; NaN where undistortion failed.
        """
        z = self.settings.marker_height_m if plane_z is None else float(plane_z)
        if not math.isfinite(z) or z >= self.center[2] - 1e-6:
            raise ValueError(f"plane_z = {plane_z} must be finite and below the camera "
                             f"({self.center[2]} m)")
        at = self._table_index(pixels)
        if at is not None:
            rays = self._ray_table[at]  # type: ignore[index]
        else:  # (not undistort_normalized: the table does not apply, as just found)
            xy = self._undistort_exact(self._points(pixels, 2, "pixels"))
            rays = np.column_stack([xy, np.ones(xy.shape[0])]) @ self.R_wc.T
        s = (z - self.center[2]) / rays[:, 2]
        return self.center[:2] + s[:, None] * rays[:, :2]

    def ground_sample_distance(self, plane_z: float | None = None) -> float:
        """Size of one pixel on the plane at the optical axis [m/px] (``Z / fx``)."""
        z = self.settings.marker_height_m if plane_z is None else float(plane_z)
        return (self.center[2] - z) / self.settings.fx

    def pool_in_view(self, plane_z: float | None = None, margin_px: float = 0.0) -> bool:
        """Whether the whole pool rectangle at height ``plane_z`` lies inside the image."""
        z = self.settings.marker_height_m if plane_z is None else float(plane_z)
        s = np.linspace(0.0, 1.0, 101)
        L, W = POOL_LENGTH_M, POOL_WIDTH_M
        zero = np.zeros_like(s)
        edge = np.concatenate([np.column_stack([s * L, zero]), np.column_stack([s * L, zero + W]),
                               np.column_stack([zero, s * W]), np.column_stack([zero + L, s * W])])
        px = self.project(np.column_stack([edge, np.full(edge.shape[0], z)]))
        return bool(np.all(np.isfinite(px))
                    and np.all(px >= margin_px)
                    and np.all(px[:, 0] <= self.width - 1 - margin_px)
                    and np.all(px[:, 1] <= self.height - 1 - margin_px))

    # ------------------------------------------------------------------ CameraInfo
    def to_camera_info(self) -> dict[str, Any]:
        """Fields of a ``sensor_msgs/CameraInfo`` (ROS 2 names) except ``header`` and ``roi``.

        ``k`` (row-major 3x3, with skew), ``d`` (k1, k2, p1, p2, k3), ``r`` (identity),
        ``p`` (row-major 3x4 ``[K | 0]``), ``width``, ``height``,
        ``distortion_model = "plumb_bob"``, ``binning_x = binning_y = 0``.
        """
        P = np.hstack([self.K, np.zeros((3, 1))])
        return {
            "width": int(self.width),
            "height": int(self.height),
            "distortion_model": "plumb_bob",
            "d": [float(v) for v in self.dist],
            "k": [float(v) for v in self.K.ravel()],
            "r": [float(v) for v in np.eye(3).ravel()],
            "p": [float(v) for v in P.ravel()],
            "binning_x": 0,
            "binning_y": 0,
        }

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _points(a: ArrayLike, n: int, what: str) -> NDArray:
        arr = np.asarray(a, dtype=float)
        if arr.ndim == 1 and arr.shape[0] == n:
            arr = arr[None, :]
        if arr.ndim != 2 or arr.shape[1] != n:
            raise ValueError(f"{what} must have shape (N, {n}), got {np.shape(a)}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{what} must be finite")
        return arr
