"""The ground cue's wiring in the pipeline: both root filters get it, and a saturated MOG2 mask
falls back to the motion mask."""

import cv2
import numpy as np

from edge.fusion import synthetic as syn
from edge.fusion.ground import GroundParams, standing_root_height_m
from edge.pipeline import FusionPipeline, PipelineParams
from edge.skeleton import Skeleton


def _started(params):
    cam = syn.ceiling_camera(2)
    m = syn.motion(5, 25.0, seed=2, walk_mps=0.0)
    sk = Skeleton(syn.SUBJECT)
    bg = syn.background(seed=2)
    rng = np.random.default_rng(2)
    pipe = FusionPipeline(syn.SUBJECT, params, camera=cam)
    pipe.start(syn.render(cam, sk.forward(m.q[0], m.root[0]), bg, rng), 0, m.q[0],
               root=m.root[0])
    return pipe, cam, m


def test_both_root_filters_get_the_floor_state_and_the_cue():
    pipe, cam, m = _started(PipelineParams(ground=GroundParams()))
    floor = m.root[0, 2] - standing_root_height_m(syn.SUBJECT)
    assert pipe.ukf.feet_z == floor
    assert pipe._imu_only is not None and pipe._imu_only.feet_z == floor  # the baseline too
    off, _, _ = _started(PipelineParams())
    assert off.ukf.feet_z is None and off._imu_only.feet_z is None


def test_a_saturated_mask_falls_back_to_what_moved():
    pipe, cam, m = _started(PipelineParams(ground=GroundParams(near_edge_m=0.0, motion_gap=1)))
    root = m.root[0]
    feet = np.array([root[0], root[1], pipe.ukf.feet_z])
    uf = cam.project(feet)
    # the MOG2 mask after a lamp switch: everything is foreground
    pipe.last_mask = np.full((576, 720), 255, np.uint8)
    assert pipe._feet_cue(pipe.ukf) is None  # no motion history yet
    still = np.full((576, 720, 3), 100, np.uint8)
    moved = still.copy()
    ur = cam.project(root)
    cv2.rectangle(moved, (int(uf[0]) - 10, int(ur[1])), (int(uf[0]) + 10, int(uf[1])),
                  (250, 250, 250), -1)
    pipe._motion.push(still)
    pipe._motion.push(moved)
    pipe._motion_mask = None
    cue = pipe._feet_cue(pipe.ukf)
    assert cue is not None
    assert abs(cue[0] - uf[0]) < 6.0 and abs(cue[1] - uf[1]) < 6.0
