"""Marker detection on real OpenCV drawings and on frames of the simulator's camera renderer."""

from __future__ import annotations

import math
import time
from fractions import Fraction

import cv2
import numpy as np
import pytest

from bsr_localization.camera import CameraModel, CameraSettings
from bsr_localization.detection import (
    UNKNOWN_VARIANCE,
    DetectionSettings,
    MarkerGeometry,
    detect,
    detect_all,
    fix_from_image,
    polygon_centroid,
)
from bsr_model.config import ConfigError
from bsr_sim.camera_render import RenderSettings, TopDownRenderer

FX, FY, CX, CY, SKEW = 551.746, 550.579, 370.092, 220.353, 0.238
# default placement: optical axis over (1.75, 1.35) m, marker plane 3.2 m below the camera
X0, Y0, DEPTH = 1.75, 1.35, 3.2
SIZE = (500, 740)  # default image (rows, columns)
# the default marker (radius 0.08 m, hole 0.022 m, 0.04 m ahead) seen at 3.2 m: radius
# 0.08/3.2*fx = 13.79 px, hole 3.79 px, 6.90 px ahead; drawn at the nearest 1/16 px
R_PX, HOLE_PX, OFFSET_PX = 13.8125, 3.8125, 6.875
CLEAN = RenderSettings(noise_std=0.0, blur_sigma_px=0.0)


def _pinhole() -> CameraModel:
    return CameraModel(CameraSettings(distortion=(0.0,) * 5))


def _wrap(a: float) -> float:
    return math.remainder(a, 2 * math.pi)


def _pool_grid(n_x: int = 9, n_y: int = 7, seed: int = 0) -> np.ndarray:
    """Poses over the whole area the robot's centre can reach (0.1 m from the walls)."""
    rng = np.random.default_rng(seed)
    gx, gy = np.meshgrid(np.linspace(0.1, 3.4, n_x), np.linspace(0.1, 2.4, n_y))
    return np.column_stack([gx.ravel(), gy.ravel(), rng.uniform(-math.pi, math.pi, gx.size)])


def _errors(cam: CameraModel, renderer: TopDownRenderer, poses: np.ndarray):
    pos, yaw = [], []
    for p in poses:
        fix = fix_from_image(renderer.render(p), cam)
        assert fix is not None, f"marker missed at {p}"
        pos.append(math.hypot(fix.x - p[0], fix.y - p[1]))
        assert fix.yaw is not None, f"heading missed at {p}"
        yaw.append(_wrap(fix.yaw - p[2]))
    return np.array(pos), np.array(yaw)


def _marker_image(center: tuple[float, float], radius: float, hole: tuple[float, float] | None,
                  hole_radius: float, size: tuple[int, int] = SIZE) -> np.ndarray:
    """A marker drawn directly with OpenCV (sub-pixel centres, anti-aliased)."""
    img = np.full(size, 60, np.uint8)
    s = 16

    def pt(c: tuple[float, float]) -> tuple[int, int]:
        return (round(c[0] * s), round(c[1] * s))

    cv2.circle(img, pt(center), round(radius * 1.6 * s), 30, -1, cv2.LINE_AA, 4)
    cv2.circle(img, pt(center), round(radius * s), 235, -1, cv2.LINE_AA, 4)
    if hole is not None:
        cv2.circle(img, pt(hole), round(hole_radius * s), 30, -1, cv2.LINE_AA, 4)
    return img


def _centroid_exact(pts: np.ndarray) -> tuple[Fraction, Fraction, Fraction]:
    """Shoelace centroid in exact rational arithmetic (the reference for the float code)."""
    v = [(Fraction(float(x)), Fraction(float(y))) for x, y in pts]
    a2 = sx = sy = Fraction(0)
    for (x0, y0), (x1, y1) in zip(v, v[1:] + v[:1], strict=True):
        c = x0 * y1 - x1 * y0
        a2 += c
        sx += (x0 + x1) * c
        sy += (y0 + y1) * c
    return sx / (3 * a2), sy / (3 * a2), abs(a2) / 2


def test_polygon_centroid_against_exact_arithmetic_and_closed_forms() -> None:
    # closed forms: a rectangle and a triangle, either orientation, any start vertex
    rect = np.array([[1.0, 2.0], [5.0, 2.0], [5.0, 3.5], [1.0, 3.5]])
    for pts in (rect, rect[::-1], np.roll(rect, 2, axis=0)):
        assert polygon_centroid(pts) == pytest.approx((3.0, 2.75, 6.0), rel=1e-15)
    tri = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 6.0]])
    assert polygon_centroid(tri) == pytest.approx((1.0, 2.0, 9.0), rel=1e-15)
    # star-shaped random polygons of a marker's size, in pixels and in metres
    rng = np.random.default_rng(7)
    for scale, centre in ((15.0, (300.0, 200.0)), (0.08, (1.9, 1.6))):
        for _ in range(20):
            n = int(rng.integers(3, 140))
            th = np.sort(rng.uniform(0.0, 2 * np.pi, n))
            rad = scale * rng.uniform(0.5, 1.0, n)
            pts = np.c_[centre[0] + rad * np.cos(th), centre[1] + rad * np.sin(th)]
            ex, ey, ea = _centroid_exact(pts)
            cx, cy, a = polygon_centroid(pts)
            assert abs(cx - float(ex)) <= 1e-12 * scale and abs(cy - float(ey)) <= 1e-12 * scale
            assert a == pytest.approx(float(ea), rel=1e-12)
    # degenerate: fewer than three vertices, or collinear ones: the vertex mean, area 0
    assert polygon_centroid(np.array([[1.0, 1.0], [3.0, 5.0]])) == (2.0, 3.0, 0.0)
    assert polygon_centroid(np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]])) == (1.0, 1.0, 0.0)


def test_detection_centres_are_the_contour_area_centroids() -> None:
    # the pixel-space centres (cv2.moments) agree with the float shoelace of the same contour
    img = np.zeros(SIZE, np.uint8)
    cv2.ellipse(img, (300, 200), (40, 25), 30.0, 0, 360, 255, -1)
    cv2.circle(img, (315, 205), 8, 0, -1)
    det = detect_all(img, DetectionSettings(min_circularity=0.5))[0]
    cx, cy, _ = polygon_centroid(det.contour_px)
    assert det.center_px == pytest.approx((cx, cy), abs=1e-9)
    hx, hy, _ = polygon_centroid(det.hole_contour_px)
    assert det.hole_px == pytest.approx((hx, hy), abs=1e-9)


def test_opencv_drawn_marker_decoded_by_hand() -> None:
    # disc centre at pixel (300.25, 400.5), hole 6.875 px to the right (+u = pool +x)
    img = _marker_image((300.25, 400.5), R_PX, (300.25 + OFFSET_PX, 400.5), HOLE_PX)
    det = detect(img)
    assert det is not None and det.candidates == 1
    # a binary contour's centroid is good to about 0.1 px (0.6 mm at 3.2 m)
    np.testing.assert_allclose(det.center_px, (300.25, 400.5), atol=0.1)
    assert det.hole_px is not None
    np.testing.assert_allclose(det.hole_px, (300.25 + OFFSET_PX, 400.5), atol=0.15)
    # through the pinhole camera by hand: y_n = (v - cy)/fy, x_n = (u - cx - skew y_n)/fx,
    # depth 3.2 m below a camera over (1.75, 1.35); image v grows towards pool -y
    yn = (400.5 - CY) / FY
    xn = (300.25 - CX - SKEW * yn) / FX
    fix = fix_from_image(img, _pinhole())
    assert fix is not None
    assert fix.x == pytest.approx(X0 + DEPTH * xn, abs=4e-4)
    assert fix.y == pytest.approx(Y0 - DEPTH * yn, abs=4e-4)
    assert fix.yaw == pytest.approx(0.0, abs=0.02)
    np.testing.assert_allclose(np.diag(fix.covariance), [0.003**2, 0.003**2, 0.03**2])


def test_rendered_frame_decoded_by_hand() -> None:
    # robot at pool (2.39, 1.03) facing +x: 0.64 m along +x and 0.32 m along -y from the
    # optical axis at a depth of 3.2 m -> normalized (0.2, 0.1) -> pixel
    # (551.746*0.2 + 0.238*0.1 + 370.092, 550.579*0.1 + 220.353) = (480.4650, 275.4109);
    # the hole, 0.04 m further along +x, 0.04/3.2*551.746 = 6.8968 px to the right.
    cam = _pinhole()
    img = TopDownRenderer(cam, settings=CLEAN).render([2.39, 1.03, 0.0])
    det = detect(img)
    assert det is not None
    np.testing.assert_allclose(det.center_px, (480.4650, 275.4109), atol=0.1)
    assert det.hole_px is not None
    np.testing.assert_allclose(det.hole_px, (480.4650 + 6.8968, 275.4109), atol=0.15)
    # facing +y (pool) is facing up in the image (-v)
    det = detect(TopDownRenderer(cam, settings=CLEAN).render([2.39, 1.03, math.pi / 2]))
    assert det is not None and det.hole_px is not None
    assert det.hole_px[1] == pytest.approx(275.4109 - 0.04 / 3.2 * FY, abs=0.15)


def test_noise_free_fixes_over_the_whole_pool() -> None:
    # the default camera: Table 2's K and full distortion, the pool's corners at r = 0.7
    cam = CameraModel()
    pos, yaw = _errors(cam, TopDownRenderer(cam, settings=CLEAN), _pool_grid())
    rms = float(np.sqrt(np.mean(pos**2)))
    assert rms <= 0.01 and pos.max() <= 0.01  # required; measured about 0.45 mm RMS
    assert rms <= 0.002  # half a pixel (2.9 mm) would already be a bug
    assert np.max(np.abs(yaw)) < 0.05


@pytest.mark.parametrize("noisy", [RenderSettings(),  # the renderer's defaults: 2 levels, 0.6 px
                                   RenderSettings(noise_std=10.0, blur_sigma_px=1.0)])
def test_noisy_blurred_fixes_over_the_whole_pool(noisy: RenderSettings) -> None:
    cam = CameraModel()
    pos, yaw = _errors(cam, TopDownRenderer(cam, settings=noisy, seed=5), _pool_grid(seed=1))
    rms = float(np.sqrt(np.mean(pos**2)))
    assert rms <= 0.03  # required; measured about 0.35 mm and 0.7 mm RMS (1.6 mm max)
    assert float(np.sqrt(np.mean(yaw**2))) < 0.05


def test_table2_distortion_field() -> None:
    # the default camera (Table 2's full polynomial on its 740 x 500 field): 40 random poses
    # anywhere the robot can be, the strongly distorted corners included
    cam = CameraModel()
    rng = np.random.default_rng(2)
    renderer = TopDownRenderer(cam, settings=CLEAN)
    poses = np.column_stack([rng.uniform(0.1, 3.4, 40), rng.uniform(0.1, 2.4, 40),
                             rng.uniform(-3.1, 3.1, 40)])
    poses[:4, :2] = [[0.1, 0.1], [3.4, 0.1], [0.1, 2.4], [3.4, 2.4]]  # the four corners
    pos, _ = _errors(cam, renderer, poses)
    assert np.sqrt(np.mean(pos**2)) <= 0.01 and pos.max() < 0.002
    # undistorting only the pixel centroid is worse near the corners (measured up to 5 mm)
    naive = []
    for p in poses:
        fix = fix_from_image(renderer.render(p), cam)
        assert fix is not None and fix.detection is not None
        q = cam.pixel_to_pool([fix.detection.center_px])[0]
        naive.append(math.hypot(q[0] - p[0], q[1] - p[1]))
    assert max(naive) > pos.max()


def test_clutter_and_implausible_blobs_are_rejected() -> None:
    cam = _pinhole()
    img = TopDownRenderer(cam, settings=CLEAN).render([2.0, 1.0, 1.0])
    truth = fix_from_image(img, cam)
    assert truth is not None
    # a long glare streak and a big round bright patch with a hole elsewhere do not fool it:
    # the streak fails the circularity test, the patch (3.6x the marker's area) the metric one
    cv2.rectangle(img, (100, 100), (400, 115), 250, -1)
    cv2.circle(img, (150, 380), 26, 250, -1)  # (26/13.79)^2 = 3.6
    cv2.circle(img, (153, 380), 7, 30, -1)
    assert detect(img) is not None and detect(img).candidates == 2
    fix = fix_from_image(img, cam)
    assert fix is not None
    assert (fix.x, fix.y, fix.yaw) == (truth.x, truth.y, truth.yaw)
    # a blank pool: nothing
    assert fix_from_image(TopDownRenderer(cam, settings=CLEAN).render([-5.0, -5.0, 0.0]),
                          cam) is None
    # a round blob of the wrong size on the marker plane (within the pixel limits)
    big = _marker_image((500.0, 300.0), 26.0, (510.0, 300.0), 5.0)
    assert detect(big) is not None
    assert fix_from_image(big, cam) is None
    # a marker cut by the image border
    assert fix_from_image(_marker_image((6.0, 300.0), R_PX, None, 0.0), cam) is None


def test_marker_without_hole_gives_position_only() -> None:
    img = _marker_image((500.0, 300.0), R_PX, None, 0.0)
    fix = fix_from_image(img, _pinhole())
    assert fix is not None and fix.yaw is None
    assert fix.covariance[2, 2] == UNKNOWN_VARIANCE


def test_bad_images_are_refused() -> None:
    cam = CameraModel()
    with pytest.raises(ValueError, match="uint8"):
        detect(np.zeros(SIZE, np.float32))
    with pytest.raises(ValueError, match="shape"):
        detect(np.zeros((*SIZE, 4), np.uint8))
    with pytest.raises(ValueError, match="expects 740x500"):
        fix_from_image(np.zeros((480, 640), np.uint8), cam)
    bgr = cv2.cvtColor(TopDownRenderer(cam, settings=CLEAN).render([1.0, 1.0, 0.0]),
                       cv2.COLOR_GRAY2BGR)
    fix = fix_from_image(bgr, cam)
    assert fix is not None and fix.x == pytest.approx(1.0, abs=0.002)


def test_settings_validation() -> None:
    with pytest.raises(ConfigError, match="marker.radius_m"):
        MarkerGeometry(radius_m=0.05, hole_offset_m=0.04, hole_radius_m=0.02)
    with pytest.raises(ConfigError, match="detection.threshold"):
        DetectionSettings.from_flat({"detection.threshold": 300})
    with pytest.raises(ConfigError, match="detection.min_area_px"):
        DetectionSettings(min_area_px=5000.0, max_area_px=100.0)
    with pytest.raises(ConfigError, match="render.noise_std"):
        RenderSettings.from_flat({"render.noise_std": -1.0})


def test_renderer_is_seeded_and_adds_the_configured_noise() -> None:
    cam = CameraModel()
    pose = [1.5, 1.2, 0.3]
    s = RenderSettings(noise_std=6.0, blur_sigma_px=0.6)
    a = TopDownRenderer(cam, settings=s, seed=11)
    b = TopDownRenderer(cam, settings=s, seed=11)
    fa, fb = a.render(pose), b.render(pose)
    assert fa.dtype == np.uint8 and fa.shape == SIZE
    np.testing.assert_array_equal(fa, fb)
    assert not np.array_equal(a.render(pose), fa)  # the next frame gets other noise
    clean = a.render(pose, noise=False)
    diff = fa.astype(float) - clean
    assert np.std(diff) == pytest.approx(6.0, rel=0.05)


def test_prepared_frames_are_the_clean_frame_plus_their_noise_window() -> None:
    """prepare() (scene and noise, before the pose is known) then draw() (the robot) gives
    exactly the noise-free frame plus the frame's window of the noise field, saturated to
    uint8, over the whole image, the robot included; render() is the same two steps."""
    cam = CameraModel()
    s = RenderSettings(noise_std=6.0, blur_sigma_px=0.6)
    clean = TopDownRenderer(cam, settings=RenderSettings(noise_std=0.0, blur_sigma_px=0.6))
    r = TopDownRenderer(cam, settings=s, seed=5)
    twin = TopDownRenderer(cam, settings=s, seed=5)
    buf = np.zeros(SIZE, np.uint8)
    h, w = SIZE
    # centre, a corner of the pool, near the image edge, outside the camera's view
    for pose in ([2.0, 1.25, 0.4], [0.2, 0.2, -2.0], [4.1, 2.6, 1.0], [-9.0, -9.0, 0.0]):
        frame = r.prepare(out=buf)
        assert frame.pixels is buf and frame.noise_at is not None
        img = r.draw(pose, frame)
        oy, ox = frame.noise_at
        window = r._noise[oy:oy + h, ox:ox + w].astype(int)  # the field drawn at construction
        ref = np.clip(clean.render(pose, noise=False).astype(int) + window, 0, 255)
        np.testing.assert_array_equal(img, ref.astype(np.uint8))
        np.testing.assert_array_equal(twin.render(pose), img)
    with pytest.raises(ValueError, match="out must be"):
        r.prepare(out=np.zeros((10, 10), np.uint8))


def test_search_window_gives_the_whole_image_fix_and_falls_back() -> None:
    """A window around the marker gives bit for bit the fix of the whole-image search (its
    contour in image pixels is the same); a window that misses the marker, or cuts it, falls
    back to the whole image; clutter outside the window is not even looked at."""
    cam = CameraModel()
    r = TopDownRenderer(cam, settings=RenderSettings(noise_std=2.0), seed=4)
    for pose in _pool_grid(5, 4):
        img = r.render(pose)
        full = fix_from_image(img, cam)
        assert full is not None
        u, v = cam.project([pose[0], pose[1], cam.settings.marker_height_m])[0]
        windows = [(int(u) + du - half, int(v) + dv - half, int(u) + du + half + 1,
                    int(v) + dv + half + 1)
                   for du, dv, half in ((0, 0, 48), (20, -25, 48), (0, 0, 15))]
        windows.append((2, 2, 60, 60))  # the deck in a corner: misses the marker
        for roi in windows:
            win = fix_from_image(img, cam, roi=roi)
            assert (win.x, win.y, win.yaw) == (full.x, full.y, full.yaw)
            np.testing.assert_array_equal(win.detection.contour_px, full.detection.contour_px)
    # a bright disc far away is a candidate of the whole-image search, not of the window
    img = r.render([1.0, 1.0, 0.0])
    u, v = cam.project([1.0, 1.0, cam.settings.marker_height_m])[0]
    cv2.circle(img, (int(u) + 200, int(v) + 100), 14, 255, -1)
    window = (int(u) - 48, int(v) - 48, int(u) + 49, int(v) + 49)
    assert detect_all(img)[0].candidates == 2
    assert detect_all(img, roi=window)[0].candidates == 1
    with pytest.raises(ValueError, match="search window"):
        detect_all(img, roi=(5000, 5000, 5100, 5100))


def test_render_and_detect_are_fast() -> None:
    cam = CameraModel()
    r = TopDownRenderer(cam, seed=0)
    poses = _pool_grid(5, 4)
    r.render(poses[0])
    t0 = time.perf_counter()
    frames = [r.render(p) for p in poses]
    t_render = (time.perf_counter() - t0) / len(poses)
    t0 = time.perf_counter()
    for f in frames:
        fix_from_image(f, cam)
    t_fix = (time.perf_counter() - t0) / len(poses)
    # targets: a few ms each (measured about 1 ms render, 1 ms fix); loose for shared machines
    assert t_render < 0.02 and t_fix < 0.02
