"""Reading depth frames fast: frames read ahead in a thread (Recording.depth_frames) are the plain reader's
frames and errors; the numpy/ISA-L PNG decoder is OpenCV's bit for bit; the swap posterior's soft minimum
is scipy's logsumexp bit for bit."""

from __future__ import annotations

import struct
import threading
import zlib

import cv2
import numpy as np
import pytest
from scipy.special import logsumexp

from perception.keypoints import _soft_min
from pipeline.core import depth_png
from pipeline.core import recording as rio
from pipeline.core.errors import RecordingError
from pipeline.core.records import CameraIntrinsics, CameraPose, Recording, RecordingMeta

WIDTH, HEIGHT, N_FRAMES = 64, 40, 12


def _counts(rng: np.random.Generator) -> np.ndarray:
    """(H, W) uint16 depth counts: a ramp with noise and invalid (0) pixels, like a depth frame."""
    counts = 800 + 30 * np.arange(WIDTH)[None, :] + rng.integers(0, 60, (HEIGHT, WIDTH))
    counts[rng.random((HEIGHT, WIDTH)) < 0.1] = 0
    return counts.astype(np.uint16)


def _recording(folder) -> Recording:
    rng = np.random.default_rng(7)
    (folder / "depth").mkdir()
    files = []
    for i in range(N_FRAMES):
        files.append(folder / "depth" / rio.depth_png_name(i))
        rio.write_depth_png(files[-1], _counts(rng))
    intrinsics = CameraIntrinsics(WIDTH, HEIGHT, 50.0, 50.0, WIDTH / 2, HEIGHT / 2)
    meta = RecordingMeta(id="frames", test="free", participant="p", depth_intrinsics=intrinsics,
                         camera_pose=CameraPose(np.eye(3), np.zeros(3)), imus=())
    return Recording(path=folder, meta=meta, depth_t_s=np.arange(N_FRAMES) / 30.0, depth_files=tuple(files),
                     keypoints=None, imu=())


def _reader_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("depth-frames")]


@pytest.mark.parametrize("lookahead", [1, 4, 2 * N_FRAMES])
def test_frames_read_ahead_are_the_plain_readers(tmp_path, lookahead):
    rec = _recording(tmp_path)
    plain = [rec.depth_m(i) for i in range(N_FRAMES)]
    ahead = list(rec.depth_frames(lookahead=lookahead))
    assert len(ahead) == N_FRAMES
    for a, b in zip(ahead, plain):
        assert a.dtype == b.dtype == np.float32
        np.testing.assert_array_equal(a, b)
    some = [9, 2, 2, 5]
    for a, i in zip(rec.depth_frames(some, lookahead=lookahead), some, strict=True):
        np.testing.assert_array_equal(a, plain[i])
    assert list(rec.depth_frames([], lookahead=lookahead)) == []
    assert not _reader_threads()


@pytest.mark.parametrize("lookahead", [0, 4])
def test_a_corrupt_png_in_the_middle_fails_at_that_frame_with_the_plain_error(tmp_path, lookahead):
    rec = _recording(tmp_path)
    bad = rec.depth_files[6]
    bad.write_bytes(bad.read_bytes()[: len(bad.read_bytes()) // 2])
    with pytest.raises(RecordingError) as plain:
        rec.depth_m(6)
    read = []
    with pytest.raises(RecordingError) as ahead:
        for depth in rec.depth_frames(lookahead=lookahead):
            read.append(depth)
    assert len(read) == 6
    assert str(ahead.value) == str(plain.value)
    assert "\n" not in str(ahead.value) and str(bad) in str(ahead.value)
    assert "unreadable or corrupt image (truncated inside chunk 'IDAT')" in str(ahead.value)
    assert not _reader_threads()  # the frames read ahead are dropped, the thread is gone


def test_a_caller_that_stops_early_leaves_no_reader_behind(tmp_path):
    from contextlib import closing

    rec = _recording(tmp_path)
    with closing(rec.depth_frames(lookahead=3)) as frames:
        next(frames)
    assert not _reader_threads()


def _png(rows: np.ndarray, filters: np.ndarray) -> bytes:
    """A 16-bit greyscale PNG of counts (H, W), each row stored with filter 0 (None) or 1 (Sub)."""
    stored = rows.astype(">u2").view(np.uint8).reshape(len(rows), -1)
    sub = stored.copy()
    sub[:, 2:] = stored[:, 2:] - stored[:, :-2]  # uint8 arithmetic wraps, as the PNG filter does
    data = b"".join(bytes([f]) + (sub[y] if f else stored[y]).tobytes() for y, f in enumerate(filters))

    def chunk(kind: bytes, payload: bytes) -> bytes:
        return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))

    ihdr = struct.pack(">IIBBBBB", rows.shape[1], rows.shape[0], 16, 0, 0, 0, 0)
    return (depth_png.PNG_SIGNATURE + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(data)) + chunk(b"IEND", b""))


@pytest.mark.parametrize("png_filter, fast", [
    (None, True),  # OpenCV's default: Sub
    (cv2.IMWRITE_PNG_FILTER_NONE, True),
    (cv2.IMWRITE_PNG_FILTER_SUB, True),
    (cv2.IMWRITE_PNG_FILTER_UP, False),
    (cv2.IMWRITE_PNG_FILTER_PAETH, False),
    (cv2.IMWRITE_PNG_ALL_FILTERS, False),
])
def test_the_png_decoder_is_opencvs_bit_for_bit(tmp_path, png_filter, fast):
    rng = np.random.default_rng(3)
    counts = rng.integers(0, 65536, (HEIGHT, WIDTH)).astype(np.uint16)
    counts[:, :10] = 1234  # flat runs too, where filters differ
    path = tmp_path / "frame.png"
    params = [] if png_filter is None else [cv2.IMWRITE_PNG_FILTER, png_filter]
    assert cv2.imwrite(str(path), counts, params)
    data = path.read_bytes()
    chunks, problem = depth_png._png_chunks(memoryview(data))
    assert problem is None
    assert (depth_png._decode_grey16(chunks) is not None) == fast
    np.testing.assert_array_equal(rio.read_depth_png(path), counts)
    np.testing.assert_array_equal(rio.read_depth_png(path), cv2.imdecode(np.frombuffer(data, np.uint8),
                                                                          cv2.IMREAD_UNCHANGED))


def test_rows_unfiltered_and_sub_filtered_mixed_decode_right(tmp_path):
    rng = np.random.default_rng(4)
    counts = rng.integers(0, 65536, (HEIGHT, WIDTH)).astype(np.uint16)
    path = tmp_path / "mixed.png"
    path.write_bytes(_png(counts, rng.integers(0, 2, HEIGHT)))
    assert depth_png._decode_grey16(depth_png._png_chunks(memoryview(path.read_bytes()))[0]) is not None
    np.testing.assert_array_equal(rio.read_depth_png(path), counts)
    np.testing.assert_array_equal(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), counts)


@pytest.mark.parametrize("png_filter", [None, cv2.IMWRITE_PNG_FILTER_PAETH])
def test_a_span_of_rows_decodes_those_rows_as_the_whole_image_does(tmp_path, png_filter):
    """The depth stage decodes a frame only over the rows of its region of interest: those rows as in the
    whole image, the others 0 (the fast decoder, and any PNG for no rows) or as decoded (a PNG that goes
    to OpenCV)."""
    rng = np.random.default_rng(5)
    counts = rng.integers(0, 65536, (HEIGHT, WIDTH)).astype(np.uint16)
    path = tmp_path / "frame.png"
    assert cv2.imwrite(str(path), counts, [] if png_filter is None else [cv2.IMWRITE_PNG_FILTER, png_filter])
    for v0, v1 in ((3, 11), (0, HEIGHT), (5, HEIGHT + 40), (-4, 2), (7, 7), (0, 0)):
        part = rio.read_depth_png(path, rows=(v0, v1))
        inside = slice(max(v0, 0), min(v1, HEIGHT))
        assert part.shape == counts.shape and part.dtype == np.uint16
        np.testing.assert_array_equal(part[inside], counts[inside])
        outside = np.ones(HEIGHT, bool)
        outside[inside] = False
        zeros = png_filter is None or inside.start >= inside.stop
        np.testing.assert_array_equal(part[outside], 0 if zeros else counts[outside])


def test_a_png_whose_stream_does_not_fit_its_header_goes_to_opencv(tmp_path):
    counts = np.full((HEIGHT, WIDTH), 1000, np.uint16)
    data = _png(counts, np.ones(HEIGHT, int))
    short = _png(counts[:-1], np.ones(HEIGHT - 1, int))  # one row less of image data than IHDR says
    ihdr_end = 8 + 8 + 13 + 4
    chunks, problem = depth_png._png_chunks(memoryview(data[:ihdr_end] + short[ihdr_end:]))
    assert problem is None
    assert depth_png._decode_grey16(chunks) is None


def test_the_soft_minimum_is_scipys_logsumexp_bit_for_bit():
    rng = np.random.default_rng(5)
    for k in range(2000):
        costs = rng.normal(0.0, 10.0 ** rng.uniform(-3, 3), (2, 2, 2))
        if k % 5 == 0:
            costs[1] = costs[0]  # ties
        if k % 7 == 0:
            costs[0, 0, 0] = np.inf
        for axis in (0, 2):
            np.testing.assert_array_equal(_soft_min(costs, axis), -logsumexp(-costs, axis=axis))
