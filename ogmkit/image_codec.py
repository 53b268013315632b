"""Camera images in the store: a Zarr v3 codec that keeps each image of a chunk as a JPEG, WebP,
AVIF or PNG file's bytes (encoded and decoded by Pillow).

The ``camera`` array is ``(camera_time, view, rgb, cam_y, cam_x)`` uint8, chunked one camera time
per chunk. :class:`ImageCodec` is the array's array -> bytes codec (in place of Zarr's ``bytes``):
a chunk of shape ``(..., 3, H, W)`` becomes a small frame (magic, image count, byte lengths)
followed by one encoded image per ``(3, H, W)`` slice, and decodes back to the same shape, so every
reader keeps seeing plain uint8 arrays. A CRC-32C codec follows it (the image formats do not check
themselves), so a damaged chunk fails to decode instead of returning wrong pixels.

Why Pillow: it is already a dependency, its JPEG is libjpeg-turbo (the fastest decoder measured here,
see ``benchmarks/cameras.py``), and its wheels carry WebP and AVIF. The codec is registered with
Zarr under the name ``ogmkit.image`` when this module is imported (``ogmkit.store`` does), so a
store written with it opens wherever ogmkit is installed.
"""
from __future__ import annotations

import io
import struct
from dataclasses import dataclass

import numpy as np
from zarr.abc.codec import ArrayBytesCodec
from zarr.core.common import parse_named_configuration
from zarr.registry import register_codec

from .schema import CAMERA_CODECS

__all__ = ["ImageCodec", "CAMERA_CODECS", "camera_codecs", "encode_image", "decode_image_bytes"]

CODEC_NAME = "ogmkit.image"
_MAGIC = b"OGMI"
_PIL_FORMAT = {"jpeg": "JPEG", "webp": "WEBP", "avif": "AVIF", "png": "PNG"}


def encode_image(img: np.ndarray, fmt: str, quality: int) -> bytes:
    """One ``(3, H, W)`` uint8 image as the bytes of a ``fmt`` file (``quality`` 1-100; ignored by PNG)."""
    from PIL import Image
    im = Image.fromarray(np.ascontiguousarray(np.moveaxis(img, 0, -1)), "RGB")
    buf = io.BytesIO()
    if fmt == "png":
        im.save(buf, "PNG", compress_level=1)
    elif fmt == "jpeg":
        im.save(buf, "JPEG", quality=int(quality), subsampling="4:2:0" if quality < 90 else "4:4:4")
    elif fmt == "webp":
        im.save(buf, "WEBP", quality=int(quality), method=4)
    else:
        im.save(buf, _PIL_FORMAT[fmt], quality=int(quality))
    return buf.getvalue()


def decode_image_bytes(data: bytes, shape: tuple[int, int]) -> np.ndarray:
    """The ``(3, H, W)`` uint8 image in ``data``; a file of another size or mode is an error."""
    from PIL import Image
    with Image.open(io.BytesIO(data)) as im:
        im = im.convert("RGB") if im.mode != "RGB" else im
        arr = np.asarray(im)
    if arr.shape[:2] != tuple(shape):
        raise ValueError(f"image is {arr.shape[1]} x {arr.shape[0]}, the array expects {shape[1]} x {shape[0]}")
    return np.ascontiguousarray(np.moveaxis(arr, -1, 0))


@dataclass(frozen=True)
class ImageCodec(ArrayBytesCodec):
    """Zarr v3 array -> bytes codec: each ``(3, H, W)`` image of a uint8 chunk as an image file."""

    is_fixed_size = False
    format: str = "jpeg"
    quality: int = 90

    def __post_init__(self):
        if self.format not in _PIL_FORMAT:
            raise ValueError(f"image codec format {self.format!r}: not one of {', '.join(_PIL_FORMAT)}")
        if not 1 <= int(self.quality) <= 100:
            raise ValueError(f"image codec quality must be 1-100, got {self.quality}")

    @classmethod
    def from_dict(cls, data):
        _, config = parse_named_configuration(data, CODEC_NAME)
        return cls(**config)

    def to_dict(self):
        return {"name": CODEC_NAME, "configuration": {"format": self.format, "quality": int(self.quality)}}

    def validate(self, *, shape, dtype, chunk_grid):
        if np.dtype(dtype.to_native_dtype()) != np.uint8 or len(shape) < 3 or shape[-3] != 3:
            raise ValueError(f"{CODEC_NAME} needs a uint8 array of (..., 3, H, W) images, got {shape}")

    async def _encode_single(self, chunk_array, chunk_spec):
        a = np.asarray(chunk_array.as_numpy_array())
        images = a.reshape(-1, *a.shape[-3:])
        blobs = [encode_image(img, self.format, self.quality) for img in images]
        head = _MAGIC + struct.pack(f"<I{len(blobs)}I", len(blobs), *(len(b) for b in blobs))
        return chunk_spec.prototype.buffer.from_bytes(head + b"".join(blobs))

    async def _decode_single(self, chunk_bytes, chunk_spec):
        data = chunk_bytes.to_bytes()
        shape = tuple(chunk_spec.shape)
        n_expected = int(np.prod(shape[:-3]))
        if data[:4] != _MAGIC:
            raise ValueError(f"{CODEC_NAME}: chunk does not start with the codec's header")
        (n,) = struct.unpack_from("<I", data, 4)
        if n != n_expected:
            raise ValueError(f"{CODEC_NAME}: chunk holds {n} images, the array expects {n_expected}")
        lengths = struct.unpack_from(f"<{n}I", data, 8)
        out = np.empty((n, *shape[-3:]), np.uint8)
        pos = 8 + 4 * n
        for i, length in enumerate(lengths):
            out[i] = decode_image_bytes(data[pos:pos + length], shape[-2:])
            pos += length
        if pos != len(data):
            raise ValueError(f"{CODEC_NAME}: chunk has {len(data) - pos} bytes after its images")
        return chunk_spec.prototype.nd_buffer.from_numpy_array(out.reshape(shape))

    def compute_encoded_size(self, input_byte_length, chunk_spec):
        raise NotImplementedError("image sizes depend on the pixels")


register_codec(CODEC_NAME, ImageCodec)


def camera_codecs(codec: str, quality: int) -> dict:
    """``create_array`` keyword arguments for the camera array: ``zstd`` (lossless raw pixels, with
    the store's checksummed Zstandard), or an image format with its quality and a CRC-32C."""
    from zarr.codecs import Crc32cCodec

    from .integrity import zstd_with_checksum
    if codec not in CAMERA_CODECS:
        raise ValueError(f"camera codec {codec!r}: not one of {', '.join(CAMERA_CODECS)}")
    if codec == "zstd":
        return dict(compressors=zstd_with_checksum())
    return dict(serializer=ImageCodec(format=codec, quality=quality), compressors=Crc32cCodec())
