"""A crafted JPEG that a naive header parse misreads (issue 37): a fill byte hides the real frame header.

The file is SOI, one 0xFF fill byte, then an SOF0 declaring ``height`` x ``width``, then a small real image's
tables and scan, its EOI, and padding up to where a parser that takes the fill byte for a marker lands, where a
decoy SOF declares ``decoy``. libjpeg skips the fill byte and decodes the declared size (gigabytes at 30000 x
30000); a parser that does not sees the decoy.
"""

from __future__ import annotations

import numpy as np


def segments(data: bytes) -> list[tuple[int, bytes]]:
    """(marker, segment bytes from its 0xFF) of a plain JPEG from OpenCV, up to its SOS; then (SOS, the rest)."""
    out, i = [], 2
    while i < len(data):
        marker = data[i + 1]
        if marker == 0xDA:
            out.append((marker, data[i:]))
            return out
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        out.append((marker, data[i : i + 2 + length]))
        i += 2 + length
    raise ValueError("no scan in the JPEG")


def fill_byte_jpeg(height: int, width: int, decoy: tuple[int, int] = (64, 64)) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", np.full((decoy[0], decoy[1], 3), 128, np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    segs = segments(buf.tobytes())
    sof = bytearray(next(s for m, s in segs if m == 0xC0))
    sof[5:7], sof[7:9] = height.to_bytes(2, "big"), width.to_bytes(2, "big")
    rest = b"".join(s for m, s in segs if m not in (0xC0, 0xE0))
    body = b"\xff\xd8" + b"\xff" + bytes(sof) + rest
    # the naive parse reads the fill byte as a marker and the SOF's own two bytes (0xC0, 0x00) as its length
    lands = 2 + 2 + int.from_bytes(bytes(sof[1:3]), "big")
    if lands < len(body):
        raise ValueError("the decoy would land inside the real image")
    decoy_sof = bytearray(next(s for m, s in segs if m == 0xC0))
    decoy_sof[5:7], decoy_sof[7:9] = decoy[0].to_bytes(2, "big"), decoy[1].to_bytes(2, "big")
    return body + b"\x00" * (lands - len(body)) + bytes(decoy_sof)
