"""JPEG observations on the wire (DESIGN.md §4): an image key's value may be ``{"jpeg": [frame, ...]}``, one JPEG
(bytes) per observation step, instead of the raw uint8 array; the server decodes it before the graph.

    from client import jpeg
    policy.predict(jpeg.compress(obs, quality=90))          # every image key; or quality={"scene_image": 90}

The robot chooses the quality. Encoding and decoding need OpenCV (``pip install opencv-python-headless``); the rest
of the client does not, and this module imports it only when a frame is encoded or decoded. Frames are RGB, as the
raw arrays are.
"""

from __future__ import annotations

import os
import sys
from typing import Any

import numpy as np

from .protocol import is_frame_stack

FIELD = "jpeg"


PIXEL_LIMIT_ENV = "OPENCV_IO_MAX_IMAGE_PIXELS"  # OpenCV reads it once, when it is imported


def limit_decode_pixels(pixels: int) -> bool:
    """Make OpenCV itself refuse to decode an image of more than ``pixels`` pixels, whatever its header claims, so
    that a frame the header check misjudged still costs at most this much. It takes effect only when OpenCV is not
    imported yet in this process; returns whether it did."""
    if "cv2" in sys.modules:
        return False
    os.environ[PIXEL_LIMIT_ENV] = str(int(pixels))
    return True


def _cv2() -> Any:
    try:
        import cv2
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError("JPEG observations need OpenCV: pip install opencv-python-headless") from e
    return cv2


def is_jpeg(value: Any) -> bool:
    return isinstance(value, dict) and set(value) == {FIELD}


def encode(frames: np.ndarray, quality: int) -> dict:
    """uint8 RGB frames (n_obs_steps, H, W, 3) -> ``{"jpeg": [bytes, ...]}`` at ``quality`` (1-100)."""
    cv2 = _cv2()
    frames = np.asarray(frames)
    if not is_frame_stack(frames):
        raise ValueError(f"expected uint8 RGB frames (n_obs_steps, H, W, 3), got {frames.dtype} {list(frames.shape)}")
    if not 1 <= int(quality) <= 100:
        raise ValueError(f"JPEG quality must be in 1..100, got {quality}")
    out = []
    for f in frames:
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(f, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
        if not ok:
            raise ValueError("OpenCV could not encode a frame as JPEG")
        out.append(buf.tobytes())
    return {FIELD: out}


def compress(obs: dict, quality: int | dict[str, int]) -> dict:
    """``obs`` with its image keys JPEG-encoded: ``quality`` for every uint8 (T, H, W, 3) key, or per key."""
    if isinstance(quality, dict) and (unknown := sorted(set(quality) - set(obs))):
        raise KeyError(f"quality names keys the observation does not have: {unknown}")
    out = dict(obs)
    for k, v in obs.items():
        if is_jpeg(v):
            continue
        a = np.asarray(v)
        if isinstance(quality, dict):
            if k in quality:
                out[k] = encode(a, quality[k])
        elif is_frame_stack(a):
            out[k] = encode(a, quality)
    return out


# start-of-frame markers (ITU T.81 Table B.1): baseline, extended, progressive, lossless, in Huffman or arithmetic
# coding; C4 (DHT), C8 (JPG, reserved) and CC (DAC) share the range but carry no frame size
SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
STANDALONE_MARKERS = frozenset({0x01, *range(0xD0, 0xD8)})  # TEM and RST0-7: no length field
SOS, EOI = 0xDA, 0xD9


def frame_size(data: bytes) -> tuple[int, int] | None:
    """(height, width) from a JPEG's start-of-frame header, without decoding it; None when it cannot be read
    before decoding: no SOI, a scan or the end before any frame header, a height of 0 (defined later by a DNL
    segment), or a segment that runs past the data. Fill bytes (0xFF runs before a marker) are skipped, as libjpeg
    skips them, so the size read here is the size the decoder will use."""
    if data[:2] != b"\xff\xd8":
        return None
    i = 2
    while i < len(data):
        if data[i] != 0xFF:
            return None
        while i < len(data) and data[i] == 0xFF:  # fill bytes
            i += 1
        if i >= len(data):
            return None
        marker = data[i]
        i += 1
        if marker in STANDALONE_MARKERS:
            continue
        if marker in (0x00, 0xD8, SOS, EOI):  # a stuffed byte, a second SOI, or entropy data before any frame
            return None
        if i + 2 > len(data):
            return None
        length = int.from_bytes(data[i : i + 2], "big")
        if length < 2 or i + length > len(data):
            return None
        if marker in SOF_MARKERS:
            if length < 8:
                return None
            height = int.from_bytes(data[i + 3 : i + 5], "big")
            width = int.from_bytes(data[i + 5 : i + 7], "big")
            return (height, width) if height and width else None
        i += length
    return None


def decode(value: dict, shape: tuple[int, ...]) -> np.ndarray:
    """``{"jpeg": [bytes, ...]}`` -> uint8 RGB (n_obs_steps, H, W, 3) matching ``shape``; ValueError saying what
    does not match (checked from each header before anything is decoded)."""
    frames = value[FIELD]
    if not isinstance(frames, list) or not all(isinstance(f, bytes) for f in frames):
        raise ValueError("'jpeg' must be a list of JPEG files (bytes), one per observation step")
    if len(frames) != shape[0]:
        raise ValueError(f"expected {shape[0]} JPEG frames (n_obs_steps), got {len(frames)}")
    want = tuple(shape[1:3])
    for i, f in enumerate(frames):
        size = frame_size(f)
        if size is None:
            raise ValueError(f"frame {i} is not a JPEG file")
        if size != want:
            raise ValueError(f"frame {i} is {size[0]}x{size[1]}, the model takes {want[0]}x{want[1]}")
    cv2 = _cv2()
    out = np.empty(shape, np.uint8)
    for i, f in enumerate(frames):
        try:
            img = cv2.imdecode(np.frombuffer(f, np.uint8), cv2.IMREAD_COLOR)
        except cv2.error:
            img = None
        if img is None or img.shape != (*want, 3):
            raise ValueError(f"frame {i} does not decode to a {want[0]}x{want[1]} RGB image")
        out[i] = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return out
