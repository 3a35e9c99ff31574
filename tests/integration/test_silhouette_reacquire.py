"""A lost body found again (PipelineParams.colour + .silhouette) on the simulated rig.

The shipped short scenario is run through the pipeline from the ground-truth boxes; once the
camera is solved and the fused loop has run for a while, the fused root is thrown 0.6 m sideways
(0.5 m deeper) and every tracker moved onto the thrown pose: the state a lock-out leaves. Only
the subject's colours (learnt on the first frame) say where the body is, and the silhouette
check must put the root back, with the fused joints near the truth again; without it the same
run stays off.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from edge.fusion import evaluate as ev
from edge.fusion.silhouette import SilhouetteParams
from edge.pipeline import FusionPipeline, PipelineParams, box_around, boxes_from_points
from edge.skeleton import TRACKED_ROWS
from edge.types import JOINTS
from edge.vision.colour import ColourParams

SCENARIO = Path(__file__).resolve().parents[2] / "drivers/sim/scenarios/short_test.toml"
THROW_AT = 60  # frame (the camera is solved at frame ~30)


@pytest.fixture(scope="module")
def rig_inputs():
    from drivers.sim.rig import Rig

    rig = Rig.from_scenario(SCENARIO)
    inp = ev.scenario_inputs(rig)
    frames = list(ev.rig_frames(rig, inp["q"], inp["n"]))
    return rig.subject, frames, inp["truth_px"]


def _run(rig_inputs, silhouette: bool) -> tuple[np.ndarray, FusionPipeline]:
    subject, frames, truth = rig_inputs
    # skin=None: this is the silhouette alone. With the skin hand cue (on by default since
    # session 12) the thrown run also comes back without the silhouette (measured: the last
    # frames 10.5 px off without it, 8.3 px with it)
    params = PipelineParams(colour=ColourParams(combine="none"),
                            silhouette=SilhouetteParams(lockout_only=False, every_frames=5)
                            if silhouette else None, skin=None)
    pipe = FusionPipeline(subject, params, with_imu_only=False)
    err = np.full(len(frames), np.nan)
    for k, t_ns, image, q in frames:
        if k == 0:
            pipe.start(image, t_ns, q, boxes_from_points(truth[0], subject, params.box_m))
            continue
        res = pipe.step(image, t_ns, q)
        err[k] = float(np.mean(np.linalg.norm(res.fused_px - truth[k], axis=1)))
        if k == THROW_AT:
            ukf = pipe.ukf
            assert ukf is not None, "the camera should be solved by now"
            ukf.place_root(ukf.root + np.array([0.6, -0.6, 0.0]), 0.05)
            px = pipe.camera.project(ukf.predicted_joints()[list(TRACKED_ROWS)])
            for i, j in enumerate(JOINTS):
                pipe._trackers[j].relocate(box_around(px[i], 40.0))  # type: ignore[attr-defined]
    return err, pipe


def test_the_subject_colours_bring_a_thrown_root_back(rig_inputs) -> None:
    err_on, pipe = _run(rig_inputs, silhouette=True)
    err_off, _ = _run(rig_inputs, silhouette=False)
    before = float(np.nanmean(err_on[THROW_AT - 20:THROW_AT]))
    placed = [d for d in pipe.silhouette_log if d["place"] and d["frame"] > THROW_AT]
    assert placed, pipe.silhouette_log
    assert placed[0]["frame"] <= THROW_AT + 10
    checks, moved = pipe.silhouette_counts["ours"]
    assert moved >= len(placed) and checks == len([d for d in pipe.silhouette_log
                                                   if d["filter"] == "ours"])
    tail_on = float(np.nanmean(err_on[-20:]))
    tail_off = float(np.nanmean(err_off[-20:]))
    assert tail_off > 2.0 * tail_on, (tail_on, tail_off)
    assert tail_on < before + 15.0, (before, tail_on)
