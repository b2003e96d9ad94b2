"""Carry JPEG metadata (EXIF, XMP, ICC profile) from an original photo to its warped copy.

OpenCV encodes pixels only; this splices the original's APP1 (Exif, XMP) and APP2
(ICC) segments into the new file right after its SOI/JFIF header, byte for byte.
"""
from __future__ import annotations

_SOI = b"\xff\xd8"


def metadata_segments(data: bytes) -> list[bytes]:
    """The APP1/APP2 segments (marker included) of a JPEG byte string, in file order."""
    if not data.startswith(_SOI):
        return []
    out, pos = [], 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            break
        marker = data[pos + 1]
        if marker == 0xFF:          # fill byte
            pos += 1
            continue
        if marker in (0xD9, 0xDA):  # EOI, start of scan: no more headers
            break
        length = int.from_bytes(data[pos + 2:pos + 4], "big")
        if length < 2 or pos + 2 + length > len(data):
            break
        if marker in (0xE1, 0xE2):
            out.append(data[pos:pos + 2 + length])
        pos += 2 + length
    return out


def with_metadata(encoded: bytes, segments: list[bytes]) -> bytes:
    """``encoded`` (a JPEG from OpenCV) with ``segments`` inserted after SOI and any APP0."""
    if not segments or not encoded.startswith(_SOI):
        return encoded
    pos = 2
    while encoded[pos:pos + 2] == b"\xff\xe0":   # keep JFIF APP0 first, as the standard wants
        pos += 2 + int.from_bytes(encoded[pos + 2:pos + 4], "big")
    return encoded[:pos] + b"".join(segments) + encoded[pos:]
