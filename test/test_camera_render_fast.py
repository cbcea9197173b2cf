"""The renderer's per-frame fast path against the slow, obvious one.

``TopDownRenderer.draw`` projects the robot's outlines with
``CameraModel.normalized_to_pixels`` (numpy) from offsets rotated into the camera frame once,
rounds all three outlines in one pass and adds the pixel noise as two saturating uint8
operations. Here the vertices are checked against ``cv2.projectPoints`` and the frames, pixel
for pixel, against the drawing path it replaced (kept below as ``reference_draw``: every
outline sampled in ``pool``, projected with ``CameraModel.project``, filled one by one, the
noise added with ``cv2.add(..., dtype=CV_8U)`` of the int16 field, and a wider window
redrawn: the renderer's window reaches only as far past the robot as its anti-aliased edges
and the blur kernel do).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from bsr_localization.camera import CameraModel, CameraSettings  # noqa: E402
from bsr_localization.detection import MarkerGeometry  # noqa: E402
from bsr_sim.camera_render import Frame, RenderSettings, TopDownRenderer  # noqa: E402

SHIFT = 4


# ---------------------------------------------------------------------------- reference
def circle(cx: float, cy: float, r: float, z: float, n: int) -> np.ndarray:
    a = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    unit = np.column_stack([np.cos(a), np.sin(a)])
    out = np.empty((n, 3))
    np.multiply(unit, r, out=out[:, :2])
    out[:, 0] += cx
    out[:, 1] += cy
    out[:, 2] = z
    return out


def reference_outlines(r: TopDownRenderer, pose: tuple[float, float, float]) -> np.ndarray:
    """The three outlines in ``pool`` (robot top, marker disc, hole), shape (320, 3)."""
    x, y, th = pose
    m, s = r.marker, r.settings
    z = r.camera.settings.marker_height_m
    hx = x + m.hole_offset_m * math.cos(th)
    hy = y + m.hole_offset_m * math.sin(th)
    return np.vstack([circle(x, y, s.robot_radius_m, z, 128), circle(x, y, m.radius_m, z, 128),
                      circle(hx, hy, m.hole_radius_m, z, 64)])


def reference_fill(r: TopDownRenderer, img: np.ndarray, px: np.ndarray, level: int,
                   offset: tuple[int, int]) -> None:
    px = px[np.all(np.isfinite(px), axis=1)]
    if px.shape[0] < 3:
        return
    lim = 8.0 * max(r.camera.width, r.camera.height)
    px = np.clip(px - np.asarray(offset, float), -lim, lim)
    pts = np.rint(px * (1 << SHIFT)).astype(np.int32)
    cv2.fillPoly(img, [pts.reshape(-1, 1, 2)], int(level), cv2.LINE_AA, SHIFT)


def reference_draw(r: TopDownRenderer, pose: tuple[float, float, float],
                   frame: Frame) -> np.ndarray:
    """The drawing path before the fast one (the same steps, cv2.projectPoints per frame)."""
    img = frame.pixels
    s, m = r.settings, r.marker
    outlines = reference_outlines(r, pose)
    allpx = r.camera.project(outlines)
    robot_px, marker_px, hole_px = allpx[:128], allpx[128:256], allpx[256:]
    bpx = robot_px if s.robot_radius_m >= m.radius_m else marker_px
    if not np.all(np.isfinite(bpx)):
        return img
    h, w = img.shape
    # the window and patch margins of that path (wider than the renderer's now: the frames
    # must come out the same, only less is redrawn)
    sigma = s.blur_sigma_px
    margin = int(math.ceil(4.0 * sigma)) + 2 if sigma > 0 else 0
    pad = margin + 2
    u0 = max(int(math.floor(bpx[:, 0].min())) - pad, 0)
    v0 = max(int(math.floor(bpx[:, 1].min())) - pad, 0)
    u1 = min(int(math.ceil(bpx[:, 0].max())) + pad + 1, w)
    v1 = min(int(math.ceil(bpx[:, 1].max())) + pad + 1, h)
    if u1 <= u0 or v1 <= v0:
        return img
    e = margin
    pu0, pv0 = max(u0 - e, 0), max(v0 - e, 0)
    pu1, pv1 = min(u1 + e, w), min(v1 + e, h)
    patch = r._raw[pv0:pv1, pu0:pu1].copy()
    off = (pu0, pv0)
    if s.robot_radius_m > 0:
        reference_fill(r, patch, robot_px, s.robot_level, off)
    reference_fill(r, patch, marker_px, s.marker_level, off)
    reference_fill(r, patch, hole_px, s.robot_level, off)
    inner = r._blur(patch)[v0 - pv0:v1 - pv0, u0 - pu0:u1 - pu0]
    if frame.noise_at is not None:
        oy, ox = frame.noise_at
        inner = cv2.add(inner, r._noise[oy + v0:oy + v1, ox + u0:ox + u1], dtype=cv2.CV_8U)
    img[v0:v1, u0:u1] = inner
    return img


def cv2_pixels(cam: CameraModel, points_pool: np.ndarray) -> np.ndarray:
    """cv2.projectPoints of pool points with the camera's pose, K and distortion, plus the
    skew that OpenCV leaves out, shape (N, 2)."""
    s = cam.settings
    rvec, _ = cv2.Rodrigues(cam.R_cw)
    tvec = -cam.R_cw @ cam.center
    K = np.array([[s.fx, 0.0, s.cx], [0.0, s.fy, s.cy], [0.0, 0.0, 1.0]])
    px, _ = cv2.projectPoints(points_pool.reshape(-1, 1, 3), rvec, tvec, K, cam.dist)
    px = px.reshape(-1, 2)
    px[:, 0] += s.skew * (px[:, 1] - s.cy) / s.fy
    return px


# ---------------------------------------------------------------------------- cases
CAMERAS = {
    "default": CameraSettings(),
    "yawed_skewed": CameraSettings(yaw_rad=0.4, skew=2.5, position_m=(1.6, 1.3)),
}

SETTINGS = {
    "default": RenderSettings(),
    "no_robot_disc": RenderSettings(robot_radius_m=0.0),
    "robot_smaller_than_marker": RenderSettings(robot_radius_m=0.03, blur_sigma_px=1.3),
    "sharp_noiseless": RenderSettings(blur_sigma_px=0.0, noise_std=0.0),
}


def poses(cam: CameraModel, n_random: int = 120) -> list[tuple[float, float, float]]:
    """Random poses over and around the pool, poses whose robot lies at or across each image
    edge (found through the inverse mapping) and poses far out of view."""
    rng = np.random.default_rng(7)
    out = [(float(rng.uniform(-0.6, 4.1)), float(rng.uniform(-0.6, 3.1)),
            float(rng.uniform(-7.0, 7.0))) for _ in range(n_random)]
    w, h = cam.width, cam.height
    edge_px = []
    for t in np.linspace(0.02, 0.98, 7):
        for d in (-30.0, -8.0, 0.0, 5.0, 25.0):
            edge_px += [(d, t * h), (w - 1 - d, t * h), (t * w, d), (t * w, h - 1 - d)]
    for u, v in [(-30.0, -30.0), (w + 20.0, h + 20.0), (-5.0, h + 5.0), (w + 5.0, -5.0)]:
        edge_px.append((u, v))
    xy = cam.pixel_to_pool(np.array(edge_px))
    for (x, y), th in zip(xy, rng.uniform(-math.pi, math.pi, len(xy)), strict=True):
        if np.all(np.isfinite([x, y])):
            out.append((float(x), float(y), float(th)))
    out += [(30.0, 1.0, 0.2), (-25.0, -40.0, 1.0), (1.75, 1.25, 0.0), (1.75, 1.25, math.pi)]
    return out


@pytest.mark.parametrize("cam_name", sorted(CAMERAS))
def test_outline_vertices_match_cv2_project_points(cam_name):
    cam = CameraModel(CAMERAS[cam_name])
    r = TopDownRenderer(cam, settings=RenderSettings(), seed=1)
    worst, worst_far, n_near = 0.0, 0.0, 0
    for pose in poses(cam):
        x, y, th = pose
        m = r.marker
        hx = x + m.hole_offset_m * math.cos(th)
        hy = y + m.hole_offset_m * math.sin(th)
        got = r._project_outlines(x, y, hx, hy).T
        want = cv2_pixels(cam, reference_outlines(r, pose))
        err = np.abs(got - want)
        near = np.abs(want) < 1e4  # within a few image sizes (the renderer's clip is 8)
        n_near += int(np.count_nonzero(near))
        worst = max(worst, float(np.max(err[near], initial=0.0)))
        # far off (the robot 30 m away: pixels ~1e10) the two agree to rounding relatively
        worst_far = max(worst_far, float(np.max(err[~near] / np.abs(want[~near]),
                                                initial=0.0)))
    assert n_near > 50_000
    assert worst < 1e-9, worst
    assert worst_far < 1e-13, worst_far


@pytest.mark.parametrize("cam_name", sorted(CAMERAS))
def test_normalized_to_pixels_matches_project(cam_name):
    cam = CameraModel(CAMERAS[cam_name])
    rng = np.random.default_rng(3)
    P = np.column_stack([rng.uniform(-1.0, 4.5, 2000), rng.uniform(-1.0, 3.5, 2000),
                         rng.uniform(0.0, 1.2, 2000)])
    pc = (P - cam.center) @ cam.R_cw.T
    xy = np.ascontiguousarray((pc[:, :2] / pc[:, 2:]).T)
    got = cam.normalized_to_pixels(xy)
    assert got.shape == (2, 2000)
    np.testing.assert_allclose(got.T, cv2_pixels(cam, P), rtol=0.0, atol=1e-9)
    pp = np.array([cam.project_point(*p) for p in P])
    np.testing.assert_allclose(got.T, pp, rtol=0.0, atol=1e-9)


@pytest.mark.parametrize("set_name", sorted(SETTINGS))
@pytest.mark.parametrize("cam_name", sorted(CAMERAS))
def test_frames_are_pixel_identical_to_the_reference_path(cam_name, set_name):
    cam = CameraModel(CAMERAS[cam_name])
    r = TopDownRenderer(cam, MarkerGeometry(), SETTINGS[set_name], seed=11)
    drawn = 0
    for pose in poses(cam):
        frame = r.prepare()
        ref = Frame(frame.pixels.copy(), frame.noise_at)
        before = frame.pixels.copy()
        got = r.draw(np.array(pose), frame)
        want = reference_draw(r, pose, ref)
        assert got is frame.pixels
        np.testing.assert_array_equal(got, want, err_msg=f"pose {pose}")
        drawn += int(np.any(got != before))
    assert drawn > 100  # most poses put the robot (partly) in view


def test_render_with_list_and_noise_free_frames_match_the_reference():
    cam = CameraModel()
    r = TopDownRenderer(cam, seed=2)
    for pose in [(0.2, 0.3, 1.0), [3.3, 2.2, -2.0], (1.0, 2.4, 0.5)]:
        got = r.render(pose, noise=False)
        want = reference_draw(r, tuple(float(v) for v in pose), Frame(r._background.copy(),
                                                                      None))
        np.testing.assert_array_equal(got, want)


def test_prepared_noise_equals_the_int16_field_added_with_saturation():
    r = TopDownRenderer(CameraModel(), settings=RenderSettings(noise_std=60.0), seed=4)
    for _ in range(5):
        frame = r.prepare()
        oy, ox = frame.noise_at
        h, w = frame.pixels.shape
        want = cv2.add(r._background, r._noise[oy:oy + h, ox:ox + w], dtype=cv2.CV_8U)
        np.testing.assert_array_equal(frame.pixels, want)
        # (and both saturate: noise of 60 grey levels clips at 0 and 255 somewhere)
        exact = r._background.astype(int) + r._noise[oy:oy + h, ox:ox + w]
        assert np.any(exact > 255) or np.any(exact < 0)


def test_overflowing_and_invalid_poses():
    r = TopDownRenderer(CameraModel(), seed=5)
    for pose in [(1e150, 1.0, 0.0), (-1e200, 3e180, 1.0)]:
        frame = r.prepare()
        ref = Frame(frame.pixels.copy(), frame.noise_at)
        before = frame.pixels.copy()
        with np.errstate(all="ignore"):
            got = r.draw(np.array(pose), frame)
            want = reference_draw(r, pose, ref)
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(got, before)  # nothing in view
    for bad in [(1.0, math.nan, 0.0), (1.0, 2.0), [[1.0, 2.0, 3.0]], (math.inf, 1.0, 0.0)]:
        with pytest.raises(ValueError, match="finite"):
            r.render(bad)
