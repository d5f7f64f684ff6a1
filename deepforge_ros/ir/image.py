"""Decoding ``sensor_msgs/Image`` payloads of an IR camera into temperatures (C).

Accepted encodings (the ones thermal cameras publish through their ROS drivers):
- ``32FC1``: one float32 per pixel, already in degrees C;
- ``16UC1`` / ``mono16``: raw uint16 counts, converted with the camera's linear radiometric
  calibration ``C = (raw - raw_offset) / raw_scale`` (for example scale 10, offset 1000 gives
  0.1 K per count with 0 C at count 1000).
Everything else, and every inconsistency between the header fields and the payload, is refused
with a reason (``ImageDecodeError``), never guessed. Plain numpy, no ROS imports: the node passes
the message's fields.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

FLOAT_ENCODINGS = ("32FC1",)
RAW_ENCODINGS = ("16UC1", "mono16")
ENCODINGS = FLOAT_ENCODINGS + RAW_ENCODINGS
MAX_PIXELS = 4096 * 4096  # far above any thermal camera; guards against absurd headers


class ImageDecodeError(ValueError):
    """The image cannot be turned into temperatures; the message says why."""


def decode_temperature_image(
    encoding: str, height: int, width: int, step: int, is_bigendian: bool,
    data: bytes | bytearray | memoryview | npt.NDArray[np.uint8],
    raw_scale: float = 10.0, raw_offset: float = 1000.0,
) -> npt.NDArray[np.float32]:
    """(height, width) float32 temperatures in C from an Image's fields."""
    if encoding not in ENCODINGS:
        raise ImageDecodeError(f"unsupported encoding {encoding!r}; expected one of "
                               f"{', '.join(ENCODINGS)}")
    if height <= 0 or width <= 0:
        raise ImageDecodeError(f"empty image ({height} x {width})")
    if height * width > MAX_PIXELS:
        raise ImageDecodeError(f"image of {height} x {width} px exceeds {MAX_PIXELS} px")
    itemsize = 4 if encoding in FLOAT_ENCODINGS else 2
    if step < width * itemsize:
        raise ImageDecodeError(f"step {step} B is shorter than a row of {width} x {itemsize} B")
    buffer = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data
    if buffer.size != step * height:
        raise ImageDecodeError(f"payload has {buffer.size} B, header says {height} rows x "
                               f"{step} B = {step * height} B")
    rows = buffer.reshape(height, step)[:, : width * itemsize]
    order = ">" if is_bigendian else "<"
    if encoding in FLOAT_ENCODINGS:
        image = np.ascontiguousarray(rows).view(f"{order}f4").reshape(height, width)
        return image.astype(np.float32)
    if not (math.isfinite(raw_scale) and raw_scale > 0.0 and math.isfinite(raw_offset)):
        raise ImageDecodeError(f"raw_scale must be positive and raw_offset finite, got "
                               f"{raw_scale}, {raw_offset}")
    counts = np.ascontiguousarray(rows).view(f"{order}u2").reshape(height, width)
    return ((counts.astype(np.float32) - np.float32(raw_offset)) / np.float32(raw_scale))


def encode_raw_counts(temperature_c: npt.ArrayLike, raw_scale: float = 10.0,
                      raw_offset: float = 1000.0) -> npt.NDArray[np.uint16]:
    """The inverse for a simulated raw camera: C -> uint16 counts (rounded, clipped)."""
    t = np.asarray(temperature_c, dtype=np.float64)
    counts = np.rint(np.nan_to_num(t, nan=0.0) * raw_scale + raw_offset)
    return np.clip(counts, 0, 65535).astype(np.uint16)
