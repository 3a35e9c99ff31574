"""The skin-colour hand cue (edge.vision.skin)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from edge.vision.skin import SkinError, SkinParams, find_hands, skin_mask, skin_share

SKIN = (110, 140, 185)  # BGR: a light skin (the rig's default)
SHIRT = (150, 60, 30)  # BGR: a blue shirt
WALL = (120, 125, 130)


def scene(hands: list[tuple[int, int]], face: tuple[int, int] | None = None,
          arm: bool = False) -> np.ndarray:
    im = np.full((240, 320, 3), WALL, dtype=np.uint8)
    cv2.rectangle(im, (120, 60), (200, 180), SHIRT, -1)
    for c in hands:
        cv2.ellipse(im, c, (9, 5), 30, 0, 360, SKIN, -1)
    if face is not None:
        cv2.circle(im, face, 14, SKIN, -1)
    if arm:  # a bare forearm reaching the left hand
        cv2.line(im, (60, 100), hands[0], SKIN, 12)
    return im


def test_the_chroma_box_separates_skin_from_shirt_and_wall() -> None:
    im = scene([(100, 150)])
    m = skin_mask(im, SkinParams())
    assert m[150, 100] and not m[120, 160] and not m[10, 10]
    assert skin_share(im, (90, 140, 20, 20), SkinParams()) > 0.3
    assert skin_share(im, (130, 70, 20, 20), SkinParams()) == 0.0
    assert skin_share(im, (400, 400, 20, 20), SkinParams()) == 0.0  # off the image


def test_each_hand_is_the_centroid_of_its_nearest_blob() -> None:
    im = scene([(100, 150), (230, 160)])
    pred = np.array([[108.0, 143.0], [222.0, 168.0]])  # 10-11 px off
    cues = find_hands(im, pred, np.array([30.0, 30.0]), np.array([150.0, 150.0]), None,
                      SkinParams())
    assert [c.reason for c in cues] == ["", ""]
    assert np.allclose(cues[0].uv, (100, 150), atol=0.6)
    assert np.allclose(cues[1].uv, (230, 160), atol=0.6)
    assert 0 < cues[0].distance_px < 11
    # the blobs' long axes: the ellipses' 30 deg (image angle, y down), 9 x 5 px
    for c in cues:
        assert abs(np.degrees(c.axis_rad) - 30.0) < 3.0, np.degrees(c.axis_rad)
        assert 1.6 < c.elongation < 2.0, c.elongation


def test_refusals_say_why() -> None:
    p = SkinParams()
    r30, a = np.array([30.0, 30.0]), np.array([150.0, 150.0])
    # nothing near the prediction
    far = find_hands(scene([(100, 150)]), np.array([[40.0, 40.0], [300.0, 40.0]]), r30, a,
                     None, p)
    assert all(c.uv is None and "no skin" in c.reason for c in far)
    # hands together: one blob picked by both
    both = find_hands(scene([(150, 200), (160, 203)]), np.array([[145.0, 200.0],
                                                                 [165.0, 200.0]]), r30, a,
                      None, p)
    assert all(c.uv is None and c.reason == "hands together" for c in both)
    # a bare arm makes the blob much larger than a hand
    arm = find_hands(scene([(100, 150), (230, 160)], arm=True),
                     np.array([[100.0, 150.0], [230.0, 160.0]]), r30, a, None, p)
    assert arm[0].uv is None and "too large" in arm[0].reason and arm[1].uv is not None
    # a hand at the face is not measured (the blob touches the face's disc)
    im = scene([(160, 52), (230, 160)], face=(160, 40))
    cues = find_hands(im, np.array([[160.0, 55.0], [230.0, 160.0]]), r30,
                      np.array([600.0, 150.0]), (np.array([160.0, 30.0]), 12.0), p)
    assert cues[0].uv is None and "face" in cues[0].reason and cues[1].uv is not None
    # a blob whose nearest pixel is more than max_distance_px from the prediction, and one
    # smaller than min_area_hands hands
    im2 = scene([(100, 150), (230, 160)])
    off = find_hands(im2, np.array([[100.0, 170.0], [230.0, 160.0]]), r30, a, None,
                     SkinParams(max_distance_px=12.0))
    assert off[0].uv is None and "too far" in off[0].reason and off[1].uv is not None
    small = find_hands(im2, np.array([[100.0, 150.0], [230.0, 160.0]]), r30,
                       np.array([150.0, 1500.0]), None, SkinParams(min_area_hands=0.15))
    assert small[0].uv is not None and small[1].uv is None and "too small" in small[1].reason
    # no prediction
    nan = find_hands(im, np.full((2, 2), np.nan), r30, a, None, p)
    assert all(c.uv is None and c.reason == "no prediction" for c in nan)


def test_bad_parameters_are_refused() -> None:
    with pytest.raises(SkinError, match="cr"):
        SkinParams(cr=(180, 120))
    with pytest.raises(SkinError, match="sd_px"):
        SkinParams(sd_px=0.0)
    with pytest.raises(SkinError, match="radius_px"):
        SkinParams(radius_px=(30.0, 10.0))
    with pytest.raises(SkinError, match="shares"):
        SkinParams(max_sleeve_share=1.5)
