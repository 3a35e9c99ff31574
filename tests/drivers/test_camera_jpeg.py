"""JPEG pass-through pieces: the header parser, the completeness check and the lazily decoded
frame (drivers.camera.common)."""

from __future__ import annotations

import dataclasses
import pickle

import cv2
import numpy as np
import pytest

from drivers.camera.common import JpegError, JpegFrame, check_jpeg, decode_jpeg, jpeg_size
from edge.recorder.encode import frame_info, frame_size
from edge.types import Frame


def _jpeg(img: np.ndarray, *params: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, list(params))
    assert ok
    return buf.tobytes()


@pytest.mark.parametrize("params", [(), (cv2.IMWRITE_JPEG_PROGRESSIVE, 1),
                                    (cv2.IMWRITE_JPEG_RST_INTERVAL, 4),
                                    (cv2.IMWRITE_JPEG_QUALITY, 30)])
@pytest.mark.parametrize("shape", [(576, 720, 3), (7, 13, 3), (40, 30)])
def test_jpeg_size_reads_the_frame_header(shape: tuple[int, ...], params: tuple[int, ...]
                                          ) -> None:
    img = np.random.default_rng(1).integers(0, 256, shape, dtype=np.uint8)
    data = _jpeg(img, *params)
    assert jpeg_size(data) == shape[:2]
    assert check_jpeg(data) == shape[:2]
    assert check_jpeg(data + b"\0" * 100) == shape[:2]  # zero padding after EOI


def test_check_jpeg_refuses_what_is_not_a_complete_jpeg() -> None:
    data = _jpeg(np.zeros((16, 16, 3), np.uint8))
    for bad in (b"", b"\xff\xd8", b"\x89PNG\r\n", data[:-2], data[: len(data) // 2],
                data[:20], b"\xff\xd8\xff\xda\x00\x02"):
        with pytest.raises(JpegError):
            check_jpeg(bad)


def test_jpeg_frame_decodes_on_first_read_to_the_same_pixels() -> None:
    img = np.random.default_rng(2).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    data = _jpeg(img)
    f = JpegFrame.from_jpeg("camera", 3, 10, 11, 12, data)
    assert isinstance(f, Frame) and f.jpeg == data and not f.decoded
    assert f.height_width == (48, 64) and frame_size(f) == (48, 64)
    info = frame_info(f, "jpeg", 0)  # the recorder's per-frame record: sizes from the header
    assert (info.width, info.height) == (64, 48) and not f.decoded
    pixels = f.image
    assert f.decoded and f.image is pixels
    assert np.array_equal(pixels, cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR))
    assert np.array_equal(pixels, decode_jpeg(data))
    with pytest.raises(dataclasses.FrozenInstanceError):
        f.image = pixels  # type: ignore[misc]
    g = dataclasses.replace(f, seq=4)
    assert g.seq == 4 and g.jpeg == data and g.height_width == (48, 64)
    assert np.array_equal(pickle.loads(pickle.dumps(f)).image, pixels)


def test_jpeg_frame_that_does_not_decode_raises_when_its_image_is_read() -> None:
    """A header that parses but no tables and no scan: sizes are known, pixels are not."""
    sof0 = b"\xff\xc0\x00\x11\x08\x00\x10\x00\x20\x03" + b"\x01\x22\x00\x02\x11\x01\x03\x11\x01"
    data = b"\xff\xd8" + sof0 + b"\xff\xd9"
    assert check_jpeg(data) == (16, 32)
    f = JpegFrame.from_jpeg("camera", 0, 0, 0, 0, data)
    with pytest.raises(JpegError, match="does not decode"):
        _ = f.image
    assert not f.decoded
