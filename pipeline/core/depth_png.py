"""Depth PNGs: 16-bit greyscale frames of depth counts (DESIGN.md "The recording"), written, checked by
header and size, and read (a fast path for koopgait's own plain PNGs, OpenCV for the rest)."""

from __future__ import annotations

import threading
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from isal import isal_zlib

from pipeline.core.errors import RecordingError, regular_file

if TYPE_CHECKING:
    from pipeline.core.records import CameraIntrinsics

def write_depth_png(path: str | Path, counts: np.ndarray) -> None:
    """Write a (H, W) uint16 depth image (counts of depth_scale_m, 0 = invalid) as a 16-bit PNG."""
    import cv2

    path = Path(path)
    if not isinstance(counts, np.ndarray) or counts.dtype != np.uint16 or counts.ndim != 2:
        found = f"{counts.dtype} {counts.shape}" if isinstance(counts, np.ndarray) else type(counts).__name__
        raise ValueError(f"write_depth_png: expected a (H, W) uint16 array, found {found}")
    if path.suffix.lower() != ".png":
        raise ValueError(f"write_depth_png: {path} must end in .png")
    if not cv2.imwrite(str(path), counts):
        raise OSError(f"could not write {path}")


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_chunks(data: memoryview) -> tuple[list[tuple[bytes, memoryview]], str | None]:
    """The chunks (kind, payload) of PNG bytes, and what is wrong with their structure (signature, IHDR
    first, every chunk complete and its CRC right, image data, IEND), or None. Checked before decoding
    because libpng prints its own errors on stderr ('libpng error: IDAT: CRC error'), which OpenCV's log
    level does not silence."""
    if bytes(data[:8]) != PNG_SIGNATURE:
        return [], "no PNG signature"
    pos, chunks = 8, []
    while not chunks or chunks[-1][0] != b"IEND":
        if pos + 12 > len(data):
            return chunks, f"truncated after {len(chunks)} chunks, no IEND"
        length = int.from_bytes(data[pos:pos + 4], "big")
        kind = bytes(data[pos + 4:pos + 8])
        if not kind.isalpha():
            return chunks, f"damaged chunk header at byte {pos}"
        name = kind.decode("ascii")
        end = pos + 12 + length
        if end > len(data):
            return chunks, f"truncated inside chunk {name!r}"
        if isal_zlib.crc32(data[pos + 4:end - 4]) != int.from_bytes(data[end - 4:end], "big"):
            return chunks, f"CRC error in chunk {name!r}"
        if not chunks and kind != b"IHDR":
            return chunks, f"first chunk {name!r}, expected 'IHDR'"
        chunks.append((kind, data[pos + 8:end - 4]))
        pos = end
    if all(kind != b"IDAT" for kind, _ in chunks):
        return chunks, "no image data (IDAT chunk)"
    return chunks, None


PNG_PLAIN_CHUNKS = frozenset({b"IHDR", b"IDAT", b"IEND", b"tEXt", b"zTXt", b"iTXt", b"tIME", b"pHYs"})
"""Chunks that leave a greyscale PNG's pixels as stored; a PNG with others (sBIT, tRNS, gAMA, ...) goes to
OpenCV."""
PNG_GREY16_PLAIN = b"\x10\x00\x00\x00\x00"
"""IHDR after width and height: 16 bits, greyscale, deflate, adaptive filters, not interlaced."""


def _decode_grey16(chunks: list[tuple[bytes, memoryview]], rows: tuple[int, int] | None = None
                   ) -> np.ndarray | None:
    """(H, W) uint16 of a well-formed 16-bit greyscale PNG whose rows are all unfiltered or Sub-filtered
    (what OpenCV's imwrite writes), decoded here: ISA-L's inflate, then the Sub filter undone in numpy,
    3x faster than cv2.imdecode and bit for bit the same. None for any other PNG, or a zlib stream that
    does not inflate to exactly the image: cv2.imdecode reads (or refuses) those.

    `rows` (v0, v1): only rows v0..v1-1 are decoded, the others are 0. The stream is inflated up to row
    v1 only and the filter undone on those rows only (a Sub-filtered row needs no other row); the rest of
    the stream is then not inflated, so a zlib error there goes unseen (the chunks' CRCs are checked)."""
    kinds = [kind for kind, _ in chunks]
    ihdr = bytes(chunks[0][1])
    if not set(kinds) <= PNG_PLAIN_CHUNKS or len(ihdr) != 13 or ihdr[8:] != PNG_GREY16_PLAIN:
        return None
    width, height = int.from_bytes(ihdr[:4], "big"), int.from_bytes(ihdr[4:8], "big")
    idat = [i for i, kind in enumerate(kinds) if kind == b"IDAT"]
    if width == 0 or height == 0 or idat[-1] - idat[0] + 1 != len(idat):
        return None
    v0, v1 = (0, height) if rows is None else (min(max(int(rows[0]), 0), height), min(max(int(rows[1]), 0), height))
    if v1 <= v0:  # no row needed (and a max_length of 0 would inflate everything)
        return np.zeros((height, width), np.uint16)
    size = v1 * (1 + 2 * width)
    whole = v1 == height
    inflater = isal_zlib.decompressobj()
    try:
        raw = inflater.decompress(b"".join(chunks[i][1] for i in idat), size + 1 if whole else size)
    except isal_zlib.error:
        return None
    if len(raw) != size or (whole and (not inflater.eof or inflater.unused_data)):
        return None
    lines = np.frombuffer(raw, np.uint8).reshape(v1, 1 + 2 * width)[v0:]
    filters = lines[:, 0]
    if np.any(filters > 1):
        return None
    stored = lines[:, 1:].reshape(v1 - v0, width, 2)
    pixels = np.cumsum(stored, axis=1, dtype=np.uint8)  # Sub: each byte plus the same byte of the pixel before
    unfiltered = filters == 0
    if unfiltered.any():
        pixels[unfiltered] = stored[unfiltered]
    if v0 == 0 and whole:
        return pixels.view(">u2")[..., 0].astype(np.uint16)
    counts = np.zeros((height, width), np.uint16)
    counts[v0:v1] = pixels.view(">u2")[..., 0]
    return counts


class _QuietOpenCV:
    """OpenCV's log silenced while any thread decodes a depth PNG. The log level is process-wide, so the
    first decoder in saves and sets it and the last one out restores it (frames are read ahead in a
    thread, see Recording.depth_frames)."""

    def __init__(self):
        self._lock = threading.Lock()
        self._users = 0
        self._level = None

    def __enter__(self):
        import cv2

        with self._lock:
            if self._users == 0:
                self._level = cv2.utils.logging.getLogLevel()
                cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
            self._users += 1

    def __exit__(self, *exc_info):
        import cv2

        with self._lock:
            self._users -= 1
            if self._users == 0:
                cv2.utils.logging.setLogLevel(self._level)


_QUIET_OPENCV = _QuietOpenCV()


DEPTH_PNG = "a single-channel 16-bit depth PNG (uint16 counts, 0 = invalid)"
PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"
"""The last 12 bytes of every complete PNG."""
PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}
"""IHDR colour type -> channels (3: a palette, decoded to 3)."""


def _wrong_size(path: Path, width: int, height: int, intrinsics: CameraIntrinsics) -> RecordingError:
    return RecordingError(path, f"image is {width}x{height} px but recording.yaml depth_intrinsics say "
                                f"{intrinsics.width_px}x{intrinsics.height_px}")


def check_depth_png_header(path: str | Path, intrinsics: CameraIntrinsics) -> None:
    """The quick check `koopgait inspect` makes of every depth frame, without decoding it: a regular file
    with the PNG signature, an intact IHDR saying 16-bit greyscale of the intrinsics' size, and IEND as
    its last chunk (a truncated file lacks it)."""
    path = Path(path)
    size = regular_file(path, RecordingError, f"missing; expected {DEPTH_PNG}")
    with path.open("rb") as f:
        head = f.read(33)  # signature, then IHDR: length, "IHDR", 13 bytes, CRC
        f.seek(max(size - len(PNG_IEND), 0))
        tail = f.read(len(PNG_IEND))
    if not head:
        raise RecordingError(path, f"empty file; expected {DEPTH_PNG}")
    if head[:8] != PNG_SIGNATURE:
        raise RecordingError(path, f"unreadable or corrupt image (no PNG signature); expected {DEPTH_PNG}")
    if (len(head) < 33 or head[8:16] != b"\x00\x00\x00\x0dIHDR"
            or isal_zlib.crc32(head[12:29]) != int.from_bytes(head[29:33], "big")):
        raise RecordingError(path, f"unreadable or corrupt image (damaged IHDR chunk); expected {DEPTH_PNG}")
    width, height = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    bits, colour = head[24], head[25]
    if bits <= 8:
        raise RecordingError(path, f"{bits}-bit image: wrong units (an 8-bit PNG is a visualisation, not depth "
                                   f"counts); expected {DEPTH_PNG}")
    if PNG_CHANNELS.get(colour, 0) != 1 or colour == 3:
        raise RecordingError(path, f"{PNG_CHANNELS.get(colour, 'unknown')} channels (PNG colour type {colour}); "
                                   f"expected {DEPTH_PNG}")
    if (height, width) != (intrinsics.height_px, intrinsics.width_px):
        raise _wrong_size(path, width, height, intrinsics)
    if tail != PNG_IEND:
        raise RecordingError(path, f"unreadable or corrupt image (truncated: it does not end in an IEND chunk); "
                                   f"expected {DEPTH_PNG}")


def check_depth_files(files: Sequence[Path], intrinsics: CameraIntrinsics, deep: bool = False) -> None:
    """Every depth PNG `run` would read: its header (check_depth_png_header), or with `deep` all of it."""
    for path in files:
        if deep:
            read_depth_png(path, intrinsics)
        else:
            check_depth_png_header(path, intrinsics)


def read_depth_png(path: str | Path, intrinsics: CameraIntrinsics | None = None,
                   rows: tuple[int, int] | None = None) -> np.ndarray:
    """Read a 16-bit depth PNG -> (H, W) uint16 counts; checks the size against `intrinsics` if given.
    With `rows` (v0, v1) only those rows are needed: the others may read as 0 (not decoded)."""
    import cv2

    path = Path(path)
    expected = DEPTH_PNG
    regular_file(path, RecordingError, f"missing; expected {expected}")
    data = path.read_bytes()
    if not data:
        raise RecordingError(path, f"empty file; expected {expected}")
    chunks, problem = _png_chunks(memoryview(data))
    if problem is not None:
        raise RecordingError(path, f"unreadable or corrupt image ({problem}); expected {expected}")
    counts = _decode_grey16(chunks, rows)
    if counts is None:
        with _QUIET_OPENCV:  # the line below is koopgait's
            counts = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if counts is None:
        raise RecordingError(path, f"unreadable or corrupt image; expected {expected}")
    if counts.dtype == np.uint8:
        raise RecordingError(path, f"8-bit image: wrong units (an 8-bit PNG is a visualisation, not depth "
                                   f"counts); expected {expected}")
    if counts.ndim != 2:
        raise RecordingError(path, f"{counts.shape[2]} channels; expected {expected}")
    if counts.dtype != np.uint16:
        raise RecordingError(path, f"{counts.dtype} pixels; expected {expected}")
    if intrinsics is not None and counts.shape != (intrinsics.height_px, intrinsics.width_px):
        raise _wrong_size(path, counts.shape[1], counts.shape[0], intrinsics)
    return counts


