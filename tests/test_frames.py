"""Stage 'frames' on small synthetic endoscope videos with a known field stop.

The videos are a bright random texture seen through a disc of known centre and radius (drawn
with 4x4 supersampling, so the truth is sub-pixel), on black, written with the ``mp4v`` codec
at 30 fps -- the same path the real videos take through OpenCV's FFmpeg backend.
"""

from __future__ import annotations

import math
import re

import cv2  # before anything that might import pycolmap (see DESIGN.md)
import numpy as np
import pyarrow.parquet as pq
import pytest
from cohorts import FPS, disc_coverage, write_disc_video

from calyxcheck.frames import (FieldStop, VideoError, detect_field_stop, extract_frames,
                               frames_main, frames_metadata)

BLURRED = frozenset(range(8, 14))


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    return write_disc_video(tmp_path_factory.mktemp("video") / "v01.mp4", n_frames=20,
                            blurred=BLURRED)


@pytest.fixture(scope="module")
def extracted(video, tmp_path_factory):
    out = tmp_path_factory.mktemp("frames")
    table = extract_frames(video, out / "images", stride=2, mask_path=out / "mask.png")
    return table, out


# ------------------------------------------------------------------------------ sampling
@pytest.mark.parametrize("stride", [1, 2, 3, 7])
def test_stride_sampling(video, tmp_path, stride):
    table = extract_frames(video, tmp_path / "images", stride=stride)
    expected = list(range(0, 20, stride))
    assert table.column("frame").to_pylist() == expected
    assert table.column("t_s").to_pylist() == pytest.approx([f / FPS for f in expected])
    assert table.column("file").to_pylist() == [f"{f:06d}.jpg" for f in expected]
    assert sorted(p.name for p in (tmp_path / "images").iterdir()) == [f"{f:06d}.jpg" for f in expected]
    meta = frames_metadata(table)
    assert meta["fps"] == pytest.approx(FPS)
    assert (meta["stride"], meta["n_source_frames"], meta["width"], meta["height"]) == (stride, 20, 112, 104)


def test_table_schema(extracted):
    table, _ = extracted
    assert table.schema.names == ["frame", "t_s", "file", "sharpness", "brightness"]
    assert [str(t) for t in table.schema.types] == ["int64", "double", "string", "double", "double"]


def test_frames_are_the_source_frames(video, extracted):
    """Written frame k is source frame k (not off by one): compare with a direct decode."""
    _, out = extracted
    cap = cv2.VideoCapture(str(video))
    source = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        source.append(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY).astype(np.float64))
    for k in (0, 6, 18):
        written = cv2.imread(str(out / "images" / f"{k:06d}.jpg"), cv2.IMREAD_GRAYSCALE)
        errors = [np.abs(written - s).mean() for s in source]
        assert int(np.argmin(errors)) == k


def test_png_format(video, tmp_path):
    table = extract_frames(video, tmp_path, stride=5, image_format="png")
    assert table.column("file").to_pylist() == ["000000.png", "000005.png", "000010.png", "000015.png"]
    assert cv2.imread(str(tmp_path / "000005.png")).shape == (104, 112, 3)


def test_rerun_removes_stale_frames(video, tmp_path):
    extract_frames(video, tmp_path, stride=2)
    (tmp_path / "notes.txt").write_text("kept")
    table = extract_frames(video, tmp_path, stride=5)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == sorted(table.column("file").to_pylist() + ["notes.txt"])


# ---------------------------------------------------------------------------- field stop
@pytest.mark.parametrize("width, height, cx, cy, r", [
    (112, 104, 55.3, 50.7, 44.2),    # centred-ish, sub-pixel centre
    (128, 128, 40.0, 70.5, 30.0),    # off-centre, small
    (128, 96, 64.0, 48.0, 60.0),     # wider than tall: the frame cuts the disc top and bottom
    (96, 96, 47.5, 47.5, 46.0),      # disc touching the frame almost all round
])
def test_field_stop_within_tolerance(tmp_path, width, height, cx, cy, r):
    path = write_disc_video(tmp_path / "disc.mp4", n_frames=10, width=width, height=height,
                            cx=cx, cy=cy, r=r)
    meta = frames_metadata(extract_frames(path, tmp_path / "images", stride=2))
    # The brief's tolerance is 2 px; on these clean discs the fit is within ~0.1 px.
    assert math.hypot(meta["mask_cx"] - cx, meta["mask_cy"] - cy) < 2.0
    assert abs(meta["mask_r"] - r) < 2.0


def test_mask_png(extracted):
    table, out = extracted
    meta = frames_metadata(table)
    mask = cv2.imread(str(out / "mask.png"), cv2.IMREAD_UNCHANGED)
    assert mask.shape == (104, 112) and mask.dtype == np.uint8
    assert set(np.unique(mask)) == {0, 255}
    r_mask = 44.2 - meta["mask_erode_px"]
    assert (mask > 0).sum() == pytest.approx(math.pi * r_mask**2, rel=0.03)
    # Centred on the true field stop: every pixel inside the eroded circle, none outside it.
    y, x = np.mgrid[0:104, 0:112]
    d = np.hypot(x - 55.3, y - 50.7)
    assert (mask[d < r_mask - 1.5] == 255).all() and (mask[d > r_mask + 1.5] == 0).all()
    assert not any(p.suffix == ".png" for p in (out / "images").iterdir())


def test_field_stop_mask_helper():
    m = FieldStop(10.0, 10.0, 5.0).mask(21, 21, erode_px=2)
    assert m[10, 10] == 255 and m[10, 13] == 255 and m[10, 14] == 0


def test_detect_field_stop_rejects_non_discs():
    flat = np.full((80, 80), 200, np.uint8)
    with pytest.raises(VideoError, match="dark or flat"):
        detect_field_stop(flat, name="flat.mp4")
    full = np.full((80, 80), 200, np.uint8)
    full[34:46, 34:46] = 0                  # bright up to every border: no rim to fit
    with pytest.raises(VideoError, match="full.mp4: no field stop found.*fills the frame"):
        detect_field_stop(full, name="full.mp4")
    bar = np.zeros((80, 80), np.uint8)
    bar[35:45, 5:75] = 220                  # a bright bar is not a disc
    with pytest.raises(VideoError, match="bar.mp4: no field stop found"):
        detect_field_stop(bar, name="bar.mp4")


# ------------------------------------------------- fields of other shapes, overlays, masks
def shape_coverage(width, height, inside, ss=4):
    """Fraction of each pixel for which ``inside(x, y)`` (arrays of px) holds, by supersampling."""
    off = (np.arange(ss) + 0.5) / ss - 0.5
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    return sum(inside(x + dx, y + dy) for dy in off for dx in off) / ss**2


def octagon(cx, cy, r):
    """Regular octagon of circumradius r with flat top and bottom; inside test, vertices."""
    ang = np.deg2rad(22.5 + 45 * np.arange(8))
    verts = np.column_stack([cx + r * np.cos(ang), cy + r * np.sin(ang)])
    apothem = r * np.cos(np.deg2rad(22.5))
    normals = np.deg2rad(45 * np.arange(8))

    def inside(x, y):
        return np.all([(x - cx) * np.cos(a) + (y - cy) * np.sin(a) <= apothem for a in normals],
                      axis=0)
    return inside, verts


def rounded_square(cx, cy, half, corner):
    def inside(x, y):
        dx = np.maximum(np.abs(x - cx) - (half - corner), 0)
        dy = np.maximum(np.abs(y - cy) - (half - corner), 0)
        return dx * dx + dy * dy <= corner * corner
    return inside


def write_field_video(path, cov, n_frames=12, overlay=True, fold=None, seed=1):
    """A moving texture seen through the field ``cov`` (h, w) on black, with a tower's static
    text overlay and a timestamp that changes every frame (both outside the field) when
    ``overlay``, and optionally a dark band ``fold`` = (x0, x1) across the field that never
    changes (a fold the scope never looked into)."""
    height, width = cov.shape
    rng = np.random.default_rng(seed)
    tex = rng.integers(60, 256, size=(height // 4 + n_frames, width // 4 + n_frames)).astype(np.uint8)
    tex = cv2.resize(tex, None, fx=4, fy=4, interpolation=cv2.INTER_NEAREST).astype(np.float64)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (width, height))
    for i in range(n_frames):
        img = tex[i:i + height, 2 * i:2 * i + width].copy()
        if fold is not None:
            img[:, fold[0]:fold[1]] = 8
        img = np.clip(img * cov, 0, 255).astype(np.uint8)
        if overlay:
            cv2.putText(img, "PAT 0042 CALYX", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, 255, 1)
            cv2.putText(img, f"00:00:{i:02d}", (width - 70, height - 6),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.4, 255, 1)
        writer.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    writer.release()
    return path


def _iou(a, b):
    return float((a & b).sum()) / float((a | b).sum())


def test_octagonal_field_beside_overlays(tmp_path):
    inside, verts = octagon(160.3, 121.7, 100.0)
    cov = shape_coverage(320, 240, inside)
    path = write_field_video(tmp_path / "octagon.mp4", cov)
    table = extract_frames(path, tmp_path / "images", stride=1, mask_path=tmp_path / "mask.png",
                           mask_erode_px=0)
    meta = frames_metadata(table)
    assert meta["mask_shape"] == "polygon" and len(meta["mask_outline"]) == 8
    # every corner within 1.5 px of a true corner
    got = np.array(meta["mask_outline"])
    assert np.hypot(*(got[:, None, :] - verts[None, :, :]).transpose(2, 0, 1)).min(axis=1).max() < 1.5
    mask = cv2.imread(str(tmp_path / "mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    assert _iou(mask, cov > 0.5) > 0.98
    assert not mask[:20, :120].any() and not mask[-20:, -75:].any()   # no overlay in the mask


def test_rounded_square_field(tmp_path):
    cov = shape_coverage(320, 240, rounded_square(158.0, 118.0, 95.0, 25.0))
    path = write_field_video(tmp_path / "square.mp4", cov)
    table = extract_frames(path, tmp_path / "images", stride=1, mask_path=tmp_path / "mask.png",
                           mask_erode_px=0)
    meta = frames_metadata(table)
    assert meta["mask_shape"] == "outline"
    mask = cv2.imread(str(tmp_path / "mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    assert _iou(mask, cov > 0.5) > 0.98


def test_circle_with_a_flattened_edge_is_an_outline(tmp_path):
    # an undistorted video: the circle's top cut by a curved (concave) border
    def inside(x, y):
        return ((x - 160) ** 2 + (y - 125) ** 2 <= 105**2) & (y >= 40 + 2e-4 * (x - 160) ** 2 * 10)
    cov = shape_coverage(320, 240, inside)
    path = write_field_video(tmp_path / "cut.mp4", cov)
    table = extract_frames(path, tmp_path / "images", stride=1, mask_path=tmp_path / "mask.png",
                           mask_erode_px=0)
    assert frames_metadata(table)["mask_shape"] == "outline"
    mask = cv2.imread(str(tmp_path / "mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    assert _iou(mask, cov > 0.5) > 0.98


def test_a_dark_fold_across_the_field_does_not_cut_it(tmp_path):
    cov = disc_coverage(240, 200, 121.4, 98.6, 85.0)
    path = write_field_video(tmp_path / "fold.mp4", cov, overlay=False, fold=(130, 150))
    meta = frames_metadata(extract_frames(path, tmp_path / "images", stride=1))
    assert meta["mask_shape"] == "circle"
    assert math.hypot(meta["mask_cx"] - 121.4, meta["mask_cy"] - 98.6) < 1.0
    assert abs(meta["mask_r"] - 85.0) < 1.0


def test_circle_cut_by_the_frame_edge_is_a_clipped_circle(tmp_path):
    path = write_disc_video(tmp_path / "wide.mp4", n_frames=10, width=128, height=96, cx=64.0,
                            cy=48.0, r=60.0)
    meta = frames_metadata(extract_frames(path, tmp_path / "images", stride=2))
    assert meta["mask_shape"] == "clipped_circle" and "mask_outline" not in meta
    assert (meta["crop_x0"], meta["crop_y0"], meta["scale"]) == (0.0, 0.0, 1.0)


def test_outline_mask_erosion_is_by_distance():
    inside, verts = octagon(50.0, 50.0, 40.0)
    stop = FieldStop.from_outline(verts, "polygon", 101, 101)
    full, eroded = stop.mask(101, 101) > 0, stop.mask(101, 101, erode_px=5) > 0
    assert _iou(full, inside(*np.mgrid[0:101, 0:101][::-1].astype(float))) > 0.97
    dist = cv2.distanceTransform(full.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    assert eroded.sum() < full.sum() and (dist[eroded] >= 5.5).all()
    assert eroded[50, 50] and not eroded[50, 50 + 35]     # apothem 37: 2 px short of the rim


def test_given_mask_wins_over_detection(tmp_path):
    cov = disc_coverage(160, 120, 80.0, 60.0, 50.0)
    path = write_field_video(tmp_path / "v.mp4", cov, overlay=False)
    given = np.zeros((120, 160), np.uint8)
    cv2.rectangle(given, (40, 30), (119, 89), 255, thickness=-1)
    cv2.imwrite(str(tmp_path / "given.png"), given)
    table = extract_frames(path, tmp_path / "images", stride=1, mask_path=tmp_path / "mask.png",
                           mask_erode_px=2, given_mask=tmp_path / "given.png")
    meta = frames_metadata(table)
    assert meta["mask_shape"] == "given" and meta["mask_source"] == str(tmp_path / "given.png")
    mask = cv2.imread(str(tmp_path / "mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    expect = np.zeros_like(mask)
    expect[32:88, 42:118] = True                          # the rectangle shrunk by 2 px
    assert (mask == expect).all()


def test_given_mask_of_another_size_is_refused(tmp_path):
    path = write_field_video(tmp_path / "v.mp4", disc_coverage(160, 120, 80.0, 60.0, 50.0),
                             n_frames=4, overlay=False)
    cv2.imwrite(str(tmp_path / "small.png"), np.full((60, 80), 255, np.uint8))
    with pytest.raises(VideoError, match="small.png: the mask is 80x60 px but the video is 160x120"):
        extract_frames(path, tmp_path / "images", given_mask=tmp_path / "small.png")
    with pytest.raises(VideoError, match="nothing.png: the field-of-view mask cannot be read"):
        extract_frames(path, tmp_path / "images", given_mask=tmp_path / "nothing.png")


@pytest.mark.parametrize("shape, area", [
    ("circle", math.pi * 60**2),
    ("octagon", 2 * math.sqrt(2) * 60**2),
    ("rounded_square", 120**2 - (4 - math.pi) * 15**2),
])
def test_tower_field_shapes_have_their_area(shape, area):
    from calyxcheck.synth.tower import field_coverage

    cov = field_coverage(shape, 200, 160, 99.5, 80.2, 60.0)
    assert cov.sum() == pytest.approx(area, rel=0.002)


def test_towerized_video_keeps_its_picture_inside_an_octagon(tmp_path):
    from calyxcheck.synth.tower import towerize

    src = write_disc_video(tmp_path / "src.mp4", n_frames=6, width=96, height=96, cx=47.5,
                           cy=47.5, r=46.0)
    truth = towerize(src, tmp_path / "tower.mp4", shape="octagon", size=(480, 270), max_frames=6)
    assert truth["n_frames"] == 6 and not (truth["overlay"] & (truth["coverage"] > 0)).any()
    meta = frames_metadata(extract_frames(tmp_path / "tower.mp4", tmp_path / "images", stride=1,
                                          mask_path=tmp_path / "mask.png", mask_erode_px=0))
    assert (meta["width"], meta["height"]) == (480, 270) and meta["mask_shape"] == "polygon"
    mask = cv2.imread(str(tmp_path / "mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    assert _iou(mask, truth["coverage"] >= 0.5) > 0.97 and not (mask & truth["overlay"]).any()


def test_no_field_error_says_how_to_give_a_mask(tmp_path):
    path = write_disc_video(tmp_path / "black.mp4", n_frames=6, gain=0.0)
    err = _raises_naming(path, "no field stop found")
    assert "mask_path column" in str(err) and "calibration.scopes.<scope>.mask" in str(err)


# ------------------------------------------------------------------------------- quality
def test_blurred_frames_are_less_sharp(extracted):
    table, _ = extracted
    rows = table.to_pylist()
    sharp = [r["sharpness"] for r in rows if r["frame"] not in BLURRED]
    blurred = [r["sharpness"] for r in rows if r["frame"] in BLURRED]
    assert blurred and sharp
    assert max(blurred) < 0.5 * min(sharp)


def test_brightness_inside_mask(video, tmp_path):
    bright = extract_frames(video, tmp_path / "a", stride=4).column("brightness").to_pylist()
    dim = write_disc_video(tmp_path / "dim.mp4", n_frames=20, blurred=BLURRED, gain=0.5)
    dimmed = extract_frames(dim, tmp_path / "b", stride=4).column("brightness").to_pylist()
    # Texture is uniform in 60-255, mean ~158 grey levels; inside the mask no black surround.
    assert all(140 < b < 175 for b in bright)
    assert dimmed == pytest.approx([0.5 * b for b in bright], rel=0.05)


# -------------------------------------------------------------------------------- frames_main()
def test_main_writes_table(video, tmp_path):
    out = tmp_path / "v01"
    table_path = frames_main(video, out / "images", out / "frames.parquet", out / "mask.png",
                             {"stride": 4, "jpeg_quality": 90})
    table = pq.read_table(table_path)
    assert table.column("frame").to_pylist() == [0, 4, 8, 12, 16]
    meta = frames_metadata(table_path)
    assert meta["image_dir"] == "images" and meta["mask_file"] == "mask.png"
    assert meta["stride"] == 4 and meta["video"] == "v01.mp4"
    # Atomic write: no temporary files left beside the outputs.
    assert sorted(p.name for p in out.iterdir()) == ["frames.parquet", "images", "mask.png"]
    with pytest.raises(ValueError, match="unknown frames settings: strid"):
        frames_main(video, out / "images", out / "frames.parquet", out / "mask.png", {"strid": 2})


def test_bad_parameters(video, tmp_path):
    for kwargs in ({"stride": 0}, {"stride": 1.5}, {"image_format": "tif"},
                   {"jpeg_quality": 101}, {"mask_erode_px": -1}):
        with pytest.raises(ValueError):
            extract_frames(video, tmp_path, **kwargs)


# -------------------------------------------------------------------------------- errors
def _raises_naming(path, what, **kwargs):
    with pytest.raises(VideoError, match=re.escape(str(path)) + ".*" + what) as info:
        extract_frames(path, path.parent / "out", **kwargs)
    return info.value


def test_error_missing_file(tmp_path):
    _raises_naming(tmp_path / "nope.mp4", "not found")


def test_error_zero_byte_file(tmp_path):
    (tmp_path / "empty.mp4").write_bytes(b"")
    _raises_naming(tmp_path / "empty.mp4", "cannot open")


def test_error_garbage_file(tmp_path):
    (tmp_path / "junk.mp4").write_bytes(b"this is not a video\n" * 100)
    _raises_naming(tmp_path / "junk.mp4", "cannot open")


def test_error_shorter_than_stride(tmp_path):
    path = write_disc_video(tmp_path / "short.mp4", n_frames=3)
    err = _raises_naming(path, "has 3 frame", stride=5)
    assert "fewer than the stride 5" in str(err)


def test_error_all_black(tmp_path):
    path = write_disc_video(tmp_path / "black.mp4", n_frames=6, gain=0.0)
    _raises_naming(path, "no field stop found")
    assert not (tmp_path / "out").exists()  # fails before writing any frame


def test_video_error_is_value_error():
    assert issubclass(VideoError, ValueError)


# --------------------------------------------------------------------------- working resolution
def _blob_image(width, height, points, sigma):
    """(height, width) uint8 with a Gaussian blob (sigma px) at each (x, y) px (OpenCV centres)."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    img = np.zeros((height, width))
    for px, py in points:
        img += np.exp(-((x - px) ** 2 + (y - py) ** 2) / (2 * sigma * sigma))
    return np.clip(img * 250, 0, 255).astype(np.uint8)


def _centroid(img, x, y, half):
    x0, y0 = int(round(x)) - half, int(round(y)) - half
    patch = img[y0:y0 + 2 * half + 1, x0:x0 + 2 * half + 1].astype(np.float64)
    yy, xx = np.mgrid[y0:y0 + 2 * half + 1, x0:x0 + 2 * half + 1]
    return (patch * xx).sum() / patch.sum(), (patch * yy).sum() / patch.sum()


def test_working_crop_maps_points_as_the_working_camera_does():
    """A point projected by the calibrated camera at 1920x1080 lands, after the frames stage's
    crop and resize, where working_camera projects it: within 0.05 working px (Gaussian blobs'
    centroids), so no stage sees a shifted or rescaled image."""
    from calyxcheck.camera import Camera, working_camera
    from calyxcheck.frames import working_crop

    cam = Camera(1920, 1080, 700.0, 700.0, 840.3, 541.7, (-0.2, 0.05, 0.0, 0.0, 0.0))
    stop = FieldStop(840.3, 541.7, 500.0)
    crop = working_crop(stop, 1920, 1080, 400)
    assert crop.width <= 400 and crop.height <= 400 and 0.3 < crop.scale < 0.5
    assert crop.x0 % 8 == 0 and crop.x0 <= 840.3 - 500 and crop.x0 + crop.width / crop.scale >= 840.3 + 500
    pts = np.array([[0.0, 0.0, 10.0], [3.0, -2.0, 10.0], [-4.0, 3.5, 12.0], [5.5, 4.0, 11.0]])
    uv_src = cam.project(pts)
    img = crop.apply(_blob_image(1920, 1080, uv_src, sigma=8.0))
    assert img.shape == (crop.height, crop.width) and img.dtype == np.uint8
    work = working_camera(cam, {"width": crop.width, "height": crop.height, "source_width": 1920,
                                "source_height": 1080, "crop_x0": crop.x0, "crop_y0": crop.y0,
                                "scale": crop.scale})
    for (u, v) in work.project(pts):
        cu, cv_ = _centroid(img, u, v, 8)
        assert abs(cu - u) < 0.05 and abs(cv_ - v) < 0.05, (u, v, cu, cv_)
    # the field stop follows the same map
    moved = stop.transformed(crop.x0, crop.y0, crop.scale)
    assert moved.cx == pytest.approx(work.cx) and moved.cy == pytest.approx(work.cy)
    assert moved.r == pytest.approx(500.0 * crop.scale)


def test_small_videos_are_not_cropped():
    from calyxcheck.frames import working_crop

    crop = working_crop(FieldStop(150.0, 150.0, 140.0), 320, 320, 640)
    assert crop.keeps(320, 320)
    assert working_crop(FieldStop(900.0, 540.0, 500.0), 1920, 1080, 0).keeps(1920, 1080)


def test_a_field_in_the_corner_is_cropped_without_scaling():
    """A small field at the frame's top-left corner: the crop starts at (0, 0) with scale 1
    but is smaller than the frame, and the frame is cut to it."""
    from calyxcheck.frames import working_crop

    crop = working_crop(FieldStop(139.5, 139.5, 140.0), 1920, 1080, 640)
    assert (crop.x0, crop.y0, crop.scale) == (0, 0, 1.0) and not crop.keeps(1920, 1080)
    frame = np.random.default_rng(0).integers(0, 255, (1080, 1920), np.uint8)
    out = crop.apply(frame)
    assert out.shape == (crop.height, crop.width) and np.array_equal(out, frame[:crop.height, :crop.width])


def test_calibration_of_another_size_follows_or_is_refused():
    """Calibration images at 960x540 serve 1920x1080 videos (same aspect ratio: rescaled); at
    640x480 they are refused with an error naming both sizes."""
    from calyxcheck.camera import Camera, working_camera

    half = Camera(960, 540, 350.0, 350.0, 479.5, 269.5)
    meta = {"width": 1920, "height": 1080, "video": "v.mp4"}
    full = working_camera(half, meta)
    assert (full.width, full.fx, full.cx) == (1920, 700.0, 959.5)
    with pytest.raises(ValueError, match=r"640x480 px but v.mp4 is 1920x1080 px, another aspect"):
        working_camera(Camera(640, 480, 300.0, 300.0, 319.5, 239.5), meta, "640x480")


def test_towerized_video_is_cropped_to_its_field_at_the_working_size(tmp_path):
    """A 480x270 tower recording with max_size 128: frames, mask and metadata at the working
    size; the working mask is the true field mapped by the recorded crop and scale."""
    from calyxcheck.synth.tower import towerize

    src = write_disc_video(tmp_path / "src.mp4", n_frames=6, width=96, height=96, cx=47.5,
                           cy=47.5, r=46.0)
    truth = towerize(src, tmp_path / "tower.mp4", shape="octagon", size=(480, 270), max_frames=6)
    table = extract_frames(tmp_path / "tower.mp4", tmp_path / "images", stride=1, max_size=128,
                           mask_path=tmp_path / "mask.png", mask_erode_px=0)
    meta = frames_metadata(table)
    assert (meta["source_width"], meta["source_height"]) == (480, 270)
    assert max(meta["width"], meta["height"]) == 128 and meta["scale"] < 1
    img = cv2.imread(str(tmp_path / "images" / table["file"][0].as_py()))
    assert img.shape[:2] == (meta["height"], meta["width"])
    mask = cv2.imread(str(tmp_path / "mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    s, x0, y0 = meta["scale"], meta["crop_x0"], meta["crop_y0"]
    true = cv2.warpAffine((truth["coverage"] >= 0.5).astype(np.uint8) * 255,
                          np.array([[s, 0, (0.5 - x0) * s - 0.5], [0, s, (0.5 - y0) * s - 0.5]]),
                          (meta["width"], meta["height"])) > 127
    assert _iou(mask, true) > 0.95
    assert meta["mask_cx"] == pytest.approx((truth["cx"] + 0.5 - x0) * s - 0.5, abs=1.0)


# --------------------------------------------------------------------------- real-video facts
def _disc_frames(n, width=112, height=104, cx=55.3, cy=50.7, r=44.2, seed=0):
    """The frames write_disc_video writes (grey uint8), as a list."""
    rng = np.random.default_rng(seed)
    tex = rng.integers(60, 256, size=(height // 4 + n, width // 4 + n)).astype(np.uint8)
    tex = cv2.resize(tex, None, fx=4, fy=4, interpolation=cv2.INTER_NEAREST).astype(np.float64)
    cov = disc_coverage(width, height, cx, cy, r)
    return [np.clip(tex[i:i + height, 2 * i:2 * i + width] * cov, 0, 255).astype(np.uint8)
            for i in range(n)]


def _write_h264(path, frames, times_ms):
    """An H.264 (libx264, yuv420p) mp4 whose frame i is shown at ``times_ms[i]`` (PyAV)."""
    import fractions

    av = pytest.importorskip("av", reason="PyAV writes the H.264 test videos (pip install av)")
    tb = fractions.Fraction(1, 1000)
    with av.open(str(path), "w") as out:
        st = out.add_stream("libx264", rate=30)
        st.height, st.width = frames[0].shape[:2]
        st.pix_fmt, st.time_base, st.codec_context.time_base = "yuv420p", tb, tb
        st.options = {"crf": "18"}
        for img, t in zip(frames, times_ms):
            fr = av.VideoFrame.from_ndarray(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), format="bgr24")
            fr.pts, fr.time_base = int(t), tb
            out.mux(st.encode(fr))
        out.mux(st.encode())
    return path


def test_variable_frame_rate_h264_keeps_its_timestamps(tmp_path):
    """A variable-frame-rate H.264 recording (30 fps, then 10 fps, as a capture that drops
    frames under load): t_s are the container's timestamps within 1 ms, not frame / fps with
    the average rate (off by more than 0.2 s here); the field of view is found as in an mp4v
    recording."""
    n = 30
    times = np.cumsum([0] + [33 if i < 15 else 100 for i in range(1, n)])
    path = _write_h264(tmp_path / "vfr.mp4", _disc_frames(n), times)
    table = extract_frames(path, tmp_path / "images", stride=2)
    meta = frames_metadata(table)
    assert meta["time_source"] == "timestamps" and table.num_rows == 15
    assert np.allclose(table["t_s"].to_numpy(), times[::2] / 1000.0, atol=1e-3)
    assert np.abs(table["frame"].to_numpy() / meta["fps"] - times[::2] / 1000.0).max() > 0.2
    assert abs(meta["mask_cx"] - 55.3) < 1.0 and abs(meta["mask_r"] - 44.2) < 1.0


def test_duplicated_frames_and_black_lead_in_and_tail(tmp_path):
    """A tower capture at twice the scope's rate repeats every frame, and a recording starts
    and ends on black: the field is found as without them, t_s stays increasing, repeated
    frames score alike, and the black ones score as blurred (sharpness < 1 % of the median)
    so that localize skips them (min_sharpness_rel)."""
    base = _disc_frames(16)
    black = [np.zeros_like(base[0])] * 4
    frames = black + [f for f in base for _ in range(2)] + black
    path = _write_h264(tmp_path / "dup.mp4", frames, np.arange(len(frames)) * 17)
    table = extract_frames(path, tmp_path / "images", stride=1)
    meta = frames_metadata(table)
    assert abs(meta["mask_cx"] - 55.3) < 1.0 and abs(meta["mask_r"] - 44.2) < 1.0
    t = table["t_s"].to_numpy()
    assert np.all(np.diff(t) > 0)
    sharp = table["sharpness"].to_numpy()
    med = np.median(sharp)
    assert np.all(sharp[:4] < 0.01 * med) and np.all(sharp[-4:] < 0.01 * med)
    pairs = sharp[4:-4].reshape(-1, 2)
    assert np.allclose(pairs[:, 0], pairs[:, 1], rtol=0.15)


def test_interlaced_video_is_found_and_deinterlaced(tmp_path):
    """Frames woven from two instants (the odd lines from the texture 4 px further right and
    2 px down, as 1080i tower output of a moving scope): found interlaced (comb ratio > 1.5;
    the progressive video of the same frames < 1), and the written frames are deinterlaced
    (comb ratio < 1), the field found as without weaving."""
    from calyxcheck.frames import COMB_RATIO_INTERLACED, comb_ratio

    base = _disc_frames(42)
    woven = []
    for i in range(0, 40, 2):
        f = base[i].copy()
        f[1::2] = base[i + 2][1::2]
        woven.append(f)
    path = _write_h264(tmp_path / "woven.mp4", woven, np.arange(20) * 40)
    table = extract_frames(path, tmp_path / "woven", stride=1)
    meta = frames_metadata(table)
    assert meta["interlaced"] and meta["comb_ratio"] > 1.5 > COMB_RATIO_INTERLACED
    written = [cv2.imread(str(tmp_path / "woven" / f), cv2.IMREAD_GRAYSCALE)
               for f in table["file"].to_pylist()]
    assert np.median([comb_ratio(g) for g in written]) < 1.0
    assert abs(meta["mask_cx"] - 55.3) < 1.0 and abs(meta["mask_r"] - 44.2) < 1.0
    progressive = frames_metadata(extract_frames(
        _write_h264(tmp_path / "prog.mp4", base[::2], np.arange(20) * 40), tmp_path / "prog", stride=1))
    assert not progressive["interlaced"] and progressive["comb_ratio"] < 1.0


def test_cli_frames_takes_the_working_size_and_a_mask(tmp_path):
    """`calyxcheck frames` passes --max-size (default: the stage's 640) and --mask through."""
    from calyxcheck.cli import main as cli_main
    from calyxcheck.synth.tower import towerize, write_mask

    src = write_disc_video(tmp_path / "src.mp4", n_frames=6, width=96, height=96, cx=47.5,
                           cy=47.5, r=46.0)
    truth = towerize(src, tmp_path / "tower.mp4", shape="octagon", size=(480, 270), max_frames=6)
    assert cli_main(["frames", str(tmp_path / "tower.mp4"), "--out", str(tmp_path / "a"),
                     "--stride", "1", "--max-size", "128"]) == 0
    meta = frames_metadata(tmp_path / "a" / "frames.parquet")
    assert max(meta["width"], meta["height"]) == 128 and meta["mask_source"] == "detected"
    mask = write_mask(truth["coverage"], tmp_path / "mask.png")
    assert cli_main(["frames", str(tmp_path / "tower.mp4"), "--out", str(tmp_path / "b"),
                     "--stride", "1", "--mask", str(mask)]) == 0
    meta = frames_metadata(tmp_path / "b" / "frames.parquet")
    assert (meta["width"], meta["height"]) == (480, 270) and meta["mask_source"] == str(mask)


def test_mask_iou_and_its_best_shift():
    """The benchmarks' mask comparison: a disc against itself moved by (7, -4) px has IoU < 1
    as given and 1 at the shift that undoes the move."""
    from calyxcheck.evaluation import best_shift_iou, mask_iou

    a = disc_coverage(120, 100, 60.0, 50.0, 30.0) > 0.5
    b = np.roll(np.roll(a, -4, axis=0), 7, axis=1)
    assert mask_iou(a, b) < 0.8 and mask_iou(a, a) == 1.0
    iou, dx, dy = best_shift_iou(a, b)
    assert iou == pytest.approx(1.0, abs=1e-4) and (dx, dy) == (-7, 4)
