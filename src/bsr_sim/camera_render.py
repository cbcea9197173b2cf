"""Synthetic top-down image of the pool and the robot's marker, seen through the camera model.

The image is **mono8** (``uint8``, shape ``(height, width)``): the detector works on grey
levels, one channel is a third of the bytes on the ``camera/image_raw`` topic, and nothing in
the scene needs colour.

Scene (grey levels from :class:`RenderSettings`):

* the deck around the pool; the pool walls, as the band between the floor outline (z = 0) and
  the rim (z = ``POOL_DEPTH_M``); the floor, with dark lane lines along x;
* the robot seen from above: a dark disc of ``robot_radius_m`` on the marker plane, carrying the
  marker of :class:`bsr_localization.detection.MarkerGeometry` (a bright disc with a dark hole
  ``hole_offset_m`` ahead of its centre).

Every outline is sampled densely in ``pool``, projected with
:meth:`bsr_localization.camera.CameraModel.project` (``cv2.projectPoints`` with the full
``plumb_bob`` distortion) and filled with anti-aliased ``cv2.fillPoly`` at 1/16 px precision, so
straight pool edges come out curved exactly as the lens bends them and the marker's outline is
its true distorted image (the distortion map is a diffeomorphism over the field, so the image
of a disc is the region bounded by the image of its circle).

Speed: the static scene is drawn (and blurred) once. Per frame only a patch around the robot is
redrawn and blurred, then seeded Gaussian pixel noise is added as a random window of a noise
field drawn once at construction (independent noise for every frame would cost about 5 ms at
740 x 500 with numpy; the shifted window gives a different pattern at the marker each frame).
The robot's outlines are projected per frame with
:meth:`~bsr_localization.camera.CameraModel.normalized_to_pixels` (the same model in a dozen
numpy operations, ``cv2.projectPoints``'s per-call cost being most of a frame otherwise) from
offsets rotated into the camera frame once, and filled after one rounding pass for all three.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from bsr_localization.camera import POOL_DEPTH_M, POOL_LENGTH_M, POOL_WIDTH_M, CameraModel
from bsr_localization.detection import MarkerGeometry
from bsr_model.config import Param, validate

__all__ = ["RENDER_PARAMS", "Frame", "RenderSettings", "TopDownRenderer"]

#: Declared renderer parameters.
RENDER_PARAMS: tuple[Param, ...] = (
    Param("render.noise_std", 2.0, "1-sigma Gaussian pixel noise [grey levels]", lo=0.0,
          hi=100.0),
    Param("render.blur_sigma_px", 0.6, "Gaussian blur sigma (optics, focus) [px]; 0 disables",
          lo=0.0, hi=10.0),
    Param("render.robot_radius_m", 0.15, "radius of the robot's dark top disc around the "
          "marker [m]", lo=0.0, hi=1.0),
    Param("render.lane_lines", True, "draw dark lane lines along x on the floor", kind="bool"),
    Param("render.deck_level", 90, "grey level of the deck outside the pool", kind="int",
          lo=0, hi=255),
    Param("render.wall_level", 125, "grey level of the pool walls", kind="int", lo=0, hi=255),
    Param("render.floor_level", 65, "grey level of the pool floor", kind="int", lo=0, hi=255),
    Param("render.lane_level", 35, "grey level of the lane lines", kind="int", lo=0, hi=255),
    Param("render.robot_level", 30, "grey level of the robot's top and the marker's hole",
          kind="int", lo=0, hi=255),
    Param("render.marker_level", 235, "grey level of the marker disc", kind="int", lo=0,
          hi=255),
)

_CIRCLE_VERTICES = 128
_HOLE_VERTICES = 64
_EDGE_SAMPLES = 200
_SHIFT = 4  # fillPoly fractional bits: 1/16 px


@dataclass(frozen=True)
class RenderSettings:
    """Frozen renderer settings (``render.*``; see :data:`RENDER_PARAMS`)."""

    noise_std: float = 2.0
    blur_sigma_px: float = 0.6
    robot_radius_m: float = 0.15
    lane_lines: bool = True
    deck_level: int = 90
    wall_level: int = 125
    floor_level: int = 65
    lane_level: int = 35
    robot_level: int = 30
    marker_level: int = 235

    def __post_init__(self) -> None:
        flat = {"render." + f.name: getattr(self, f.name) for f in fields(self)}
        for name, value in validate(RENDER_PARAMS, flat, where="RenderSettings").items():
            object.__setattr__(self, name.split(".", 1)[1], value)

    @classmethod
    def from_flat(cls, values: Mapping[str, Any], where: str = "") -> RenderSettings:
        """Build from dotted names (``render.*``); other keys are ignored."""
        mine = {k: v for k, v in values.items() if k.startswith("render.")}
        checked = validate(RENDER_PARAMS, mine, where=where)
        return cls(**{k.split(".", 1)[1]: v for k, v in checked.items()})


_UNIT: dict[int, NDArray] = {}


def _circle(cx: float, cy: float, r: float, z: float, n: int = _CIRCLE_VERTICES) -> NDArray:
    unit = _UNIT.get(n)
    if unit is None:  # cos / sin of the n vertex angles, once per n
        a = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
        unit = _UNIT[n] = np.column_stack([np.cos(a), np.sin(a)])
    out = np.empty((n, 3))
    np.multiply(unit, r, out=out[:, :2])
    out[:, 0] += cx
    out[:, 1] += cy
    out[:, 2] = z
    return out


def _rectangle(x0: float, y0: float, x1: float, y1: float, z: float,
               n: int = _EDGE_SAMPLES) -> NDArray:
    s = np.linspace(0.0, 1.0, n, endpoint=False)
    one = np.ones_like(s)
    xs = np.concatenate([x0 + (x1 - x0) * s, x1 * one, x1 + (x0 - x1) * s, x0 * one])
    ys = np.concatenate([y0 * one, y0 + (y1 - y0) * s, y1 * one, y1 + (y0 - y1) * s])
    return np.column_stack([xs, ys, np.full(xs.size, z)])


@dataclass
class Frame:
    """A frame being rendered (:meth:`TopDownRenderer.prepare`, then ``draw``).

    Attributes
    ----------
    pixels : ndarray, shape (height, width), uint8
        The mono8 image.
    noise_at : tuple of int or None
        ``(row, column)`` of the frame's window into the noise field (None: no noise).
    """

    pixels: NDArray
    noise_at: tuple[int, int] | None


class TopDownRenderer:
    """Render the global camera's view of the pool with the robot at a given pose.

    Parameters
    ----------
    camera : CameraModel
        The camera (its image size is the output size).
    marker : MarkerGeometry, optional
        Marker on the robot's top.
    settings : RenderSettings, optional
        Scene, noise and blur.
    seed : int, optional
        Seed of the pixel noise (``None``: fresh entropy).
    """

    def __init__(self, camera: CameraModel, marker: MarkerGeometry | None = None,
                 settings: RenderSettings | None = None, seed: int | None = None) -> None:
        self.camera = camera
        self.marker = marker or MarkerGeometry()
        self.settings = settings or RenderSettings()
        self._rng = np.random.default_rng(seed)
        h, w = camera.height, camera.width
        s = self.settings
        raw = np.full((h, w), s.deck_level, np.uint8)
        self._lim = 8.0 * max(camera.width, camera.height)  # vertex clip bound [px]
        project = camera.project
        self._fill(raw, project(_rectangle(0.0, 0.0, POOL_LENGTH_M, POOL_WIDTH_M, POOL_DEPTH_M)),
                   s.wall_level)
        self._fill(raw, project(_rectangle(0.0, 0.0, POOL_LENGTH_M, POOL_WIDTH_M, 0.0)),
                   s.floor_level)
        if s.lane_lines:
            half = 0.025
            for y in (0.625, 1.25, 1.875):
                self._fill(raw, project(_rectangle(0.3, y - half, POOL_LENGTH_M - 0.3,
                                                   y + half, 0.0)), s.lane_level)
        self._raw = raw
        # the blur's reach [px]: cv2.GaussianBlur of a uint8 image at ksize (0, 0) takes
        # cvRound(6 sigma + 1) | 1 taps; a redrawn patch reaches that far past the window it
        # pastes, the window as far past the robot's anti-aliased edges (which stay within
        # a pixel or two of the vertices' bounding box)
        ksize = int(np.rint(6.0 * s.blur_sigma_px + 1.0)) | 1 if s.blur_sigma_px > 0 else 1
        self._margin = ksize // 2
        self._pad = self._margin + 3
        self._background = self._blur(raw)
        self._noise: NDArray | None = None
        if s.noise_std > 0:
            field = self._rng.normal(0.0, s.noise_std, (2 * h, 2 * w))
            self._noise = np.clip(np.rint(field), -255, 255).astype(np.int16)
            # the field as its positive and negative parts: adding a window of the one and
            # subtracting the other, both saturating, is cv2.add(img, noise, dtype=CV_8U)
            # (the same pixels) in uint8 arithmetic, several times faster
            self._noise_up = np.clip(self._noise, 0, 255).astype(np.uint8)
            self._noise_down = np.clip(-self._noise, 0, 255).astype(np.uint8)
        # the robot's three outlines (robot top, marker disc, hole) as offsets from their
        # centres in normalized camera coordinates, once: the camera looks straight down
        # (CameraModel: z_cam = -z_pool), so every point of the marker plane has the same
        # depth and per frame only the two centres move
        m = self.marker
        radii = (s.robot_radius_m, m.radius_m, m.hole_radius_m)
        counts = (_CIRCLE_VERTICES, _CIRCLE_VERTICES, _HOLE_VERTICES)
        offsets = np.vstack([_circle(0.0, 0.0, r, 0.0, n)[:, :2]
                             for r, n in zip(radii, counts, strict=True)])
        ends = np.cumsum((0,) + counts).tolist()
        self._spans = tuple(zip(ends[:-1], ends[1:], strict=True))  # columns of each outline
        self._R_cw = camera.R_cw.tolist()
        self._center = camera.center.tolist()
        self._depth = camera.center[2] - camera.settings.marker_height_m  # [m]
        self._outline_n = (camera.R_cw[:2, :2] @ offsets.T) / self._depth  # (2, N)
        # per-frame buffers (a renderer draws one frame at a time): the outlines in
        # normalized coordinates (blocks of it and of _outline_n per centre, so that a frame
        # adds its two centres in two calls), the vertices at 1/16 px and, for
        # cv2.fillPoly, each drawn outline's view of them with its grey level; the patch
        # origin [px]
        U, split = self._outline_n, self._spans[2][0]
        self._xy = np.empty_like(U)
        self._centres = np.zeros((2, 2))  # columns: marker centre, hole centre
        self._blocks = tuple((U[:, lo:hi], self._centres[:, i:i + 1], self._xy[:, lo:hi])
                             for i, (lo, hi) in enumerate(((0, split), (split, U.shape[1]))))
        self._pts = np.empty((U.shape[1], 2), np.int32)
        self._polys = tuple(([self._pts[a:b].reshape(-1, 1, 2)], level)
                            for (a, b), level in zip(self._spans, self._levels(), strict=True)
                            if level is not None)
        self._origin = np.zeros((2, 1))
        self._outer = self._spans[0] if s.robot_radius_m >= m.radius_m else self._spans[1]

    # ------------------------------------------------------------------ drawing
    def _fill(self, img: NDArray, px: NDArray, level: int,
              offset: tuple[int, int] = (0, 0)) -> None:
        """Fill the polygon of the finite rows of ``px`` (shape (N, 2), [px]), shifted by
        ``-offset``, anti-aliased at 1/16 px."""
        px = px[np.all(np.isfinite(px), axis=1)]
        if px.shape[0] < 3:
            return
        lim = self._lim
        px = np.clip(px - np.asarray(offset, float), -lim, lim)
        pts = np.rint(px * (1 << _SHIFT)).astype(np.int32)
        cv2.fillPoly(img, [pts.reshape(-1, 1, 2)], int(level), cv2.LINE_AA, _SHIFT)

    def _blur(self, img: NDArray) -> NDArray:
        if self.settings.blur_sigma_px <= 0:
            return img.copy()
        return cv2.GaussianBlur(img, (0, 0), self.settings.blur_sigma_px,
                                borderType=cv2.BORDER_REPLICATE)

    def prepare(self, out: NDArray | None = None, noise: bool = True) -> Frame:
        """The scene without the robot, noise included: the first half of a frame.

        Everything of a frame that does not depend on the robot's pose (copying the static
        scene and adding the pixel noise, the bulk of a frame's memory traffic) can so be
        done before the pose is known; :meth:`draw` finishes it. Frames come out exactly as
        from :meth:`render`, which draws the same noise window per frame in the same order.

        Parameters
        ----------
        out : ndarray, shape (height, width), uint8, C-contiguous, optional
            The frame's pixels (e.g. a view of a message's buffer); a new array if None.
        noise : bool
            Add the configured pixel noise.
        """
        bg = self._background
        if out is None:
            out = np.empty_like(bg)
        elif out.shape != bg.shape or out.dtype != np.uint8 or not out.flags.c_contiguous:
            raise ValueError(f"out must be a C-contiguous uint8 array of shape {bg.shape}, "
                             f"got {out.dtype} {out.shape}")
        if noise and self._noise is not None:
            h, w = bg.shape
            oy = int(self._rng.integers(0, h + 1))
            ox = int(self._rng.integers(0, w + 1))
            cv2.add(bg, self._noise_up[oy:oy + h, ox:ox + w], dst=out)
            cv2.subtract(out, self._noise_down[oy:oy + h, ox:ox + w], dst=out)
            return Frame(out, (oy, ox))
        np.copyto(out, bg)
        return Frame(out, None)

    def draw(self, pose: ArrayLike, frame: Frame) -> NDArray:
        """Draw the robot at ``pose`` into a frame from :meth:`prepare`; its pixels.

        Parameters
        ----------
        pose : array_like, shape (3,)
            ``[x, y, theta]`` of the robot (marker centre) in ``pool`` [m, m, rad].
        frame : Frame
            From :meth:`prepare`, not drawn into yet.
        """
        x, y, th = self._pose(pose)
        img = frame.pixels
        m = self.marker
        hx = x + m.hole_offset_m * math.cos(th)
        hy = y + m.hole_offset_m * math.sin(th)
        # the three outlines projected at once: robot top, marker disc, hole
        px = self._project_outlines(x, y, hx, hy)  # (2, N): rows u, v [px]
        if not math.isfinite(px.sum()):  # (a pose so far off that the distortion overflowed)
            return self._draw_nonfinite(px, frame)
        a, b = self._outer
        bu0, bu1, _, _ = cv2.minMaxLoc(px[0, a:b])  # the outer outline's bounding box
        bv0, bv1, _, _ = cv2.minMaxLoc(px[1, a:b])
        win = self._window(bu0, bv0, bu1, bv1, img.shape)
        if win is None:
            return img
        (u0, v0, u1, v1), (pu0, pv0, pu1, pv1) = win
        # redraw a patch larger by the blur margin, blur it, paste its inner part (with the
        # frame's noise window over it, as over the rest of the frame)
        patch = self._raw[pv0:pv1, pu0:pu1].copy()
        # _fill's work (shift, clip, 1/16 px rounding, int32) once for the three outlines, in
        # place and into the vertex buffer the outlines' views look at, the clip only where
        # it changes anything (vertices far off the image)
        lo, hi, _, _ = cv2.minMaxLoc(px)
        origin, lim = self._origin, self._lim
        origin[0, 0], origin[1, 0] = pu0, pv0
        np.subtract(px, origin, out=px)
        if lo - max(pu0, pv0) < -lim or hi - min(pu0, pv0) > lim:
            np.clip(px, -lim, lim, out=px)
        px *= 1 << _SHIFT
        np.rint(px.T, out=self._pts, casting="unsafe")  # (integral values: the cast is exact)
        for pts, level in self._polys:
            cv2.fillPoly(patch, pts, level, cv2.LINE_AA, _SHIFT)
        self._paste(patch, win, frame)
        return img

    def _levels(self) -> tuple[int | None, int, int]:
        """Grey levels of the three outlines (None: not drawn)."""
        s = self.settings
        return (int(s.robot_level) if s.robot_radius_m > 0 else None, int(s.marker_level),
                int(s.robot_level))

    def _window(self, bu0: float, bv0: float, bu1: float, bv1: float,
                shape: tuple[int, ...]) -> tuple[tuple[int, int, int, int],
                                                 tuple[int, int, int, int]] | None:
        """The redrawn window ``(u0, v0, u1, v1)`` around the robot's bounding box [px] and
        the patch ``(pu0, pv0, pu1, pv1)`` around it, larger by the blur margin; None if
        the window is empty (the robot out of view)."""
        h, w = shape
        pad = self._pad
        u0 = max(math.floor(bu0) - pad, 0)
        v0 = max(math.floor(bv0) - pad, 0)
        u1 = min(math.ceil(bu1) + pad + 1, w)
        v1 = min(math.ceil(bv1) + pad + 1, h)
        if u1 <= u0 or v1 <= v0:
            return None
        e = self._margin
        return (u0, v0, u1, v1), (max(u0 - e, 0), max(v0 - e, 0), min(u1 + e, w),
                                  min(v1 + e, h))

    def _paste(self, patch: NDArray, win: tuple[tuple[int, int, int, int],
                                                 tuple[int, int, int, int]],
               frame: Frame) -> None:
        """Blur the redrawn patch and write its inner part into the frame, with the frame's
        noise window."""
        (u0, v0, u1, v1), (pu0, pv0, _, _) = win
        inner = self._blur(patch)[v0 - pv0:v1 - pv0, u0 - pu0:u1 - pu0]
        dst = frame.pixels[v0:v1, u0:u1]
        if frame.noise_at is None:
            dst[...] = inner
            return
        oy, ox = frame.noise_at
        cv2.add(inner, self._noise_up[oy + v0:oy + v1, ox + u0:ox + u1], dst=dst)
        cv2.subtract(dst, self._noise_down[oy + v0:oy + v1, ox + u0:ox + u1], dst=dst)

    def _draw_nonfinite(self, px: NDArray, frame: Frame) -> NDArray:
        """:meth:`draw` for outlines with non-finite vertices: each outline filled with its
        finite vertices (:meth:`_fill`), nothing drawn if the outer outline has any."""
        s, m = self.settings, self.marker
        img = frame.pixels
        a, b = self._spans[0] if s.robot_radius_m >= m.radius_m else self._spans[1]
        bpx = px[:, a:b]
        if not np.all(np.isfinite(bpx)):
            return img
        win = self._window(*bpx.min(axis=1).tolist(), *bpx.max(axis=1).tolist(), img.shape)
        if win is None:
            return img
        pu0, pv0, pu1, pv1 = win[1]
        patch = self._raw[pv0:pv1, pu0:pu1].copy()
        for (a, b), level in zip(self._spans, self._levels(), strict=True):
            if level is not None:
                self._fill(patch, px[:, a:b].T, level, (pu0, pv0))
        self._paste(patch, win, frame)
        return img

    def _project_outlines(self, x: float, y: float, hx: float, hy: float) -> NDArray:
        """Pixels of the three outlines, the marker centred at ``(x, y)`` and the hole at
        ``(hx, hy)`` in ``pool`` [m]: shape (2, N), rows u, v [px] (NaN if the marker plane
        is not in front of the camera). The model of :meth:`CameraModel.project` (agreeing
        to rounding, ~1e-11 px) at a fraction of its cost for these few hundred points."""
        d = self._depth
        if not d > 1e-9:
            return np.full(self._outline_n.shape, np.nan)
        c, R = self._center, self._R_cw
        (r00, r01, _), (r10, r11, _), _ = R
        dx, dy = x - c[0], y - c[1]
        hdx, hdy = hx - c[0], hy - c[1]
        # the centres in normalized coordinates, added to the offsets of their outlines
        cen = self._centres
        cen[0, 0] = (r00 * dx + r01 * dy) / d
        cen[1, 0] = (r10 * dx + r11 * dy) / d
        cen[0, 1] = (r00 * hdx + r01 * hdy) / d
        cen[1, 1] = (r10 * hdx + r11 * hdy) / d
        for offsets, centre, out in self._blocks:
            np.add(offsets, centre, out=out)
        return self.camera.normalized_to_pixels(self._xy)

    @staticmethod
    def _pose(pose: ArrayLike) -> tuple[float, float, float]:
        if type(pose) is np.ndarray and pose.shape == (3,) and pose.dtype == np.float64:
            x, y, th = pose.tolist()  # (e.g. the simulator's state slice: no conversion)
        else:
            p = np.asarray(pose, dtype=float)
            if p.shape != (3,):
                raise ValueError(f"pose must be a finite [x, y, theta], got {pose!r}")
            x, y, th = p.tolist()
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(th)):
            raise ValueError(f"pose must be a finite [x, y, theta], got {pose!r}")
        return x, y, th

    def render(self, pose: ArrayLike, noise: bool = True,
               out: NDArray | None = None) -> NDArray:
        """One frame with the robot at ``pose`` (:meth:`prepare`, then :meth:`draw`).

        Parameters
        ----------
        pose : array_like, shape (3,)
            ``[x, y, theta]`` of the robot (marker centre) in ``pool`` [m, m, rad].
        noise : bool
            Add the configured pixel noise (``False`` for a noise-free frame).
        out : ndarray, shape (height, width), uint8, C-contiguous, optional
            Draw the frame into this array (e.g. a view of a message's buffer) instead of a
            new one: the same pixels, without allocating and copying a frame per call.

        Returns
        -------
        ndarray, shape (height, width), uint8
            mono8 image (``out`` when given).
        """
        self._pose(pose)  # an invalid pose draws no noise window
        return self.draw(pose, self.prepare(out, noise))
