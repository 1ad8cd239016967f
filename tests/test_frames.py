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

from calyxcheck.frames import (FieldStop, VideoError, detect_field_stop, extract_frames,
                               frames_metadata, main)

FPS = 30.0


def disc_coverage(width, height, cx, cy, r, ss=4):
    """Fraction of each pixel inside the circle, by ``ss x ss`` supersampling; (h, w) float."""
    off = (np.arange(ss) + 0.5) / ss - 0.5
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    cov = np.zeros((height, width))
    for dy in off:
        for dx in off:
            cov += (x + dx - cx) ** 2 + (y + dy - cy) ** 2 <= r * r
    return cov / ss**2


def write_disc_video(path, n_frames=20, width=112, height=104, cx=55.3, cy=50.7, r=44.2,
                     blurred=(), gain=1.0, seed=0):
    """Write a textured disc on black; frames in ``blurred`` get a Gaussian blur (sigma 2.5 px).

    The texture (grey 60-255 in 4 px blocks) moves 1 px down and 2 px right per frame, as a
    scope would drift over a wall. ``gain=0`` writes an all-black video.
    """
    rng = np.random.default_rng(seed)
    tex = rng.integers(60, 256, size=(height // 4 + n_frames, width // 4 + n_frames)).astype(np.uint8)
    tex = cv2.resize(tex, None, fx=4, fy=4, interpolation=cv2.INTER_NEAREST).astype(np.float64)
    cov = disc_coverage(width, height, cx, cy, r)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (width, height))
    assert writer.isOpened()
    for i in range(n_frames):
        img = tex[i:i + height, 2 * i:2 * i + width]
        if i in blurred:
            img = cv2.GaussianBlur(img, (0, 0), 2.5)
        img = np.clip(img * cov * gain, 0, 255).astype(np.uint8)
        writer.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    writer.release()
    return path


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


# -------------------------------------------------------------------------------- main()
def test_main_writes_table(video, tmp_path):
    out = tmp_path / "v01"
    table_path = main(video, out / "images", out / "frames.parquet", out / "mask.png",
                      {"stride": 4, "jpeg_quality": 90})
    table = pq.read_table(table_path)
    assert table.column("frame").to_pylist() == [0, 4, 8, 12, 16]
    meta = frames_metadata(table_path)
    assert meta["image_dir"] == "images" and meta["mask_file"] == "mask.png"
    assert meta["stride"] == 4 and meta["video"] == "v01.mp4"
    # Atomic write: no temporary files left beside the outputs.
    assert sorted(p.name for p in out.iterdir()) == ["frames.parquet", "images", "mask.png"]
    with pytest.raises(ValueError, match="unknown frames option"):
        main(video, out / "images", out / "frames.parquet", out / "mask.png", {"strid": 2})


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
