"""The elbow from the arm's silhouette (edge.fusion.arm_silhouette): a segment's centre line
from the subject mask's edges, and the elbow measurement across that line."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from edge.fusion.arm_silhouette import (
    ArmLineParams,
    ArmSilhouetteError,
    SegmentLine,
    elbow_from_lines,
    segment_line,
)

P = ArmLineParams()


def _bar(a: tuple[float, float], b: tuple[float, float], width: int,
         background: int = 0) -> np.ndarray:
    mask = np.full((240, 320), background, np.uint8)
    cv2.line(mask, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), 255, thickness=width)
    return mask


def test_a_bar_against_the_room_gives_its_centre_line() -> None:
    a, b = np.array([80.0, 60.0]), np.array([220.0, 150.0])
    mask = _bar(tuple(a), tuple(b), 12)
    # the prediction: 7 px off across the bar and turned by 5 deg
    d = (b - a) / np.linalg.norm(b - a)
    n = np.array([-d[1], d[0]])
    rot = np.radians(5.0)
    c, s = np.cos(rot), np.sin(rot)
    pa = a + 7.0 * n
    pb = pa + np.array([[c, -s], [s, c]]) @ (b - a)
    line, why = segment_line(mask, pa, pb, 12.0, P)
    assert why == "ok" and line is not None
    assert line.profiles == len(P.fractions)
    # the true centre line's ends are within a pixel of the measured line
    assert line.distance(a) < 1.0 and line.distance(b) < 1.0
    assert abs(line.direction[0] * d[1] - line.direction[1] * d[0]) < np.sin(np.radians(1.5))
    # and the prediction's line was not
    pred = SegmentLine(pa, (pb - pa) / np.linalg.norm(pb - pa), 0.0, 0)
    assert pred.distance(b) > 10.0


def test_no_line_over_the_shirt_too_wide_or_too_short() -> None:
    a, b = (80.0, 60.0), (220.0, 150.0)
    over = _bar(a, b, 12, background=255)  # the arm over the shirt: no edges
    assert segment_line(over, np.array(a), np.array(b), 12.0, P) == (None, "no edges")
    wide = _bar(a, b, 45)  # far wider than the segment's projected diameter
    assert segment_line(wide, np.array(a), np.array(b), 12.0, P)[1] == "no edges"
    assert segment_line(_bar(a, b, 12), np.array(a), np.array(a) + 3.0, 12.0, P)[1] == "short"
    nan = np.array([np.nan, 1.0])
    assert segment_line(_bar(a, b, 12), nan, np.array(b), 12.0, P)[1] == "short"


def test_a_kinked_run_is_not_a_line() -> None:
    mask = np.zeros((240, 320), np.uint8)
    # a staircase along x: the profiles' middles jump 12 px between the 45 % and 60 % ones
    cv2.line(mask, (60, 100), (150, 100), 255, thickness=10)
    cv2.line(mask, (150, 112), (260, 112), 255, thickness=10)
    line, why = segment_line(mask, np.array([40.0, 106.0]), np.array([260.0, 106.0]), 10.0, P)
    assert line is None and why == "bent"


def test_the_elbow_moves_across_the_line_only() -> None:
    d = np.array([np.cos(0.4), np.sin(0.4)])
    line = SegmentLine(np.array([100.0, 100.0]), d, 0.5, 4)
    pred = np.array([130.0, 90.0])
    z, cov = elbow_from_lines(pred, [line], P)
    assert line.distance(z) < 1e-9
    assert abs(float(np.dot(z - pred, d))) < 1e-9  # no move along the line
    ev, vec = np.linalg.eigh(cov)
    np.testing.assert_allclose(np.sqrt(ev), [P.sd_across_px, P.sd_along_px], rtol=1e-9)
    assert abs(float(np.dot(vec[:, 1], d))) == pytest.approx(1.0)
    # two crossing lines: their intersection, pinned both ways
    other = SegmentLine(np.array([140.0, 60.0]), np.array([0.0, 1.0]), 0.5, 4)
    z2, cov2 = elbow_from_lines(pred, [line, other], P)
    t = (140.0 - 100.0) / d[0]
    # (the weak along-line terms pull it a fraction of a pixel towards the prediction)
    np.testing.assert_allclose(z2, [140.0, 100.0 + t * d[1]], atol=0.5)
    assert np.sqrt(np.linalg.eigvalsh(cov2)).max() < 2 * P.sd_across_px
    with pytest.raises(ArmSilhouetteError, match="at least one"):
        elbow_from_lines(pred, [], P)


def test_params_are_checked() -> None:
    with pytest.raises(ArmSilhouetteError, match="width"):
        ArmLineParams(width_range=(2.0, 1.0))
    with pytest.raises(ArmSilhouetteError, match="fractions"):
        ArmLineParams(fractions=(0.2, 1.2, 0.5))
    with pytest.raises(ArmSilhouetteError, match="min_profiles"):
        ArmLineParams(min_profiles=5)
    with pytest.raises(ArmSilhouetteError, match="sd_across_px"):
        ArmLineParams(sd_across_px=0.0)
    with pytest.raises(ArmSilhouetteError, match="segments"):
        ArmLineParams(segments=("hand",))
