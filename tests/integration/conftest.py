"""Fixtures shared by the integration tests that run the pipeline on the simulated rig."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest


def _run_rig_pipeline(frames: list[Any], truth: np.ndarray, subject: Any,
                      params: Any) -> tuple[Any, list[Any], np.ndarray, np.ndarray]:
    """Run a FusionPipeline (no IMU-only baseline) over ``frames`` ((k, t_ns, image, q) from
    ``evaluate.rig_frames``), started from the boxes about ``truth[0]``: (pipeline, the
    FrameResults, fused pixels (N, 6, 2), calibrated flags (N,))."""
    from edge.pipeline import FusionPipeline, boxes_from_points

    pipe = FusionPipeline(subject, params, with_imu_only=False)
    results = []
    for k, t_ns, image, q in frames:
        if k == 0:
            res = pipe.start(image, t_ns, q, boxes_from_points(truth[0], subject, params.box_m))
        else:
            res = pipe.step(image, t_ns, q)
        results.append(res)
    return (pipe, results, np.array([r.fused_px for r in results]),
            np.array([r.calibrated for r in results]))


@pytest.fixture
def run_rig_pipeline() -> Callable[..., tuple[Any, list[Any], np.ndarray, np.ndarray]]:
    """``run_rig_pipeline(frames, truth, subject, params)``: see :func:`_run_rig_pipeline`."""
    return _run_rig_pipeline
