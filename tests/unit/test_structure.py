"""Measurement noise shaped by how much a tracker's patch localises (edge.fusion.structure)."""

import numpy as np
import pytest

from edge.fusion import synthetic as syn
from edge.fusion.structure import StructureParams, noise_shape, scene_reference, structure_tensor
from edge.fusion.ukf import PoseUKF, UkfParams
from edge.skeleton import Skeleton
from edge.types import JOINTS


def _image():
    """A 200x200 float image: left half a vertical step edge, right half a textured square,
    bottom a flat area."""
    g = np.full((200, 200), 0.5, np.float32)
    x = np.arange(100, dtype=np.float32)
    # a smooth vertical edge at x = 40 in the top-left quarter (8 px wide: resolved at any box
    # size used here, so its information per unit of length is defined)
    g[:100, :100] = 0.5 + 0.4 * np.tanh((x - 40.0) / 4.0)[None, :]
    g[:100, 80:100] = 0.5
    rng = np.random.default_rng(0)
    g[:100, 120:180] = rng.uniform(0.0, 1.0, (100, 60)).astype(np.float32)
    return g


def test_the_tensor_sees_an_edge_across_itself_texture_both_ways_and_a_flat_patch_not_at_all():
    g = _image()
    edge = structure_tensor(g, (24.0, 30.0, 32.0, 32.0))  # centred on the edge at x = 40
    tex = structure_tensor(g, (134.0, 30.0, 32.0, 32.0))
    flat = structure_tensor(g, (80.0, 150.0, 32.0, 32.0))
    assert edge[0, 0] > 50 * max(edge[1, 1], 1e-9)  # the edge localises x only
    lam = np.linalg.eigvalsh(tex)
    assert lam[0] > 0.3 * lam[1] > 0  # texture localises both ways
    assert np.allclose(flat, 0.0)
    # a box twice the size over the same edge: the same step counted along twice the length
    big = structure_tensor(g, (8.0, 14.0, 64.0, 64.0))
    assert 1.4 < big[0, 0] / edge[0, 0] < 2.6
    assert np.all(np.isnan(structure_tensor(g, (np.nan, 0.0, 32.0, 32.0))))
    assert np.all(np.isnan(structure_tensor(g, (0.0, 0.0, 0.5, 32.0))))


def test_the_shape_only_raises_variance_and_only_where_the_patch_is_weak():
    g = _image()
    p = StructureParams(ref_factor=1.0, max_factor=16.0)
    edge = structure_tensor(g, (24.0, 30.0, 32.0, 32.0))
    tex = structure_tensor(g, (134.0, 30.0, 32.0, 32.0))
    flat = structure_tensor(g, (80.0, 150.0, 32.0, 32.0))
    ref = scene_reference([edge])  # the reference is half the edge's information across it
    s_tex = noise_shape(tex, ref, p)
    s_edge = noise_shape(edge, ref, p)
    s_flat = noise_shape(flat, ref, p)
    # the texture has more than the reference in every direction: untouched
    assert np.allclose(s_tex, np.eye(2))
    # the edge: across it (x) at least as much as the reference, along it (y) nothing
    assert s_edge[0, 0] == pytest.approx(1.0, abs=1e-6)
    assert s_edge[1, 1] == pytest.approx(16.0, abs=1e-6)
    assert np.allclose(s_flat, 16.0 * np.eye(2))
    for s in (s_tex, s_edge, s_flat):
        assert np.allclose(s, s.T) and np.all(np.linalg.eigvalsh(s) >= 1.0 - 1e-9)
    # nothing known: left as it was
    assert np.allclose(noise_shape(edge, float("nan"), p), np.eye(2))
    assert np.allclose(noise_shape(np.full((2, 2), np.nan), ref, p), np.eye(2))
    assert np.isnan(scene_reference([np.full((2, 2), np.nan)]))
    with pytest.raises(ValueError):
        StructureParams(max_factor=0.5)
    with pytest.raises(ValueError):
        StructureParams(ref_factor=0.0)


def _filter(seed=4):
    m = syn.motion(30, 25.0, seed=seed, walk_mps=0.0)
    cam = syn.ceiling_camera(seed)
    uv = cam.project(Skeleton(syn.SUBJECT).tracked(m.q, m.root))
    p = UkfParams(sigma_px_min=10.0, sigma_px_max=20.0, adapt_r_rate=None, root_init_m=0.03,
                  vel_init_mps=0.05)
    f = PoseUKF(syn.SUBJECT, cam, m.root[0], m.q[0], params=p)
    f.predict(0.04, m.q[1])
    return f, uv[1]


def test_a_shaped_part_pulls_the_filter_less_along_its_weak_direction_only():
    obs_shift = np.array([12.0, 12.0])  # every part answers 12 px right and 12 px down

    def moved(shapes):
        f, _ = _filter()
        before = f.predicted_pixels().copy()
        obs = {j: (*(before[i] + obs_shift), 0.9) for i, j in enumerate(JOINTS)}
        f.update(obs, shapes=shapes)
        return (f.predicted_pixels() - before).mean(axis=0)

    plain = moved(None)
    same = moved({j: np.eye(2) for j in JOINTS})
    np.testing.assert_allclose(same, plain, atol=1e-9)  # the identity changes nothing
    weak_x = moved({j: np.diag([16.0, 1.0]) for j in JOINTS})
    assert plain[0] > 2.0 and plain[1] > 2.0  # the plain update follows the answers both ways
    assert weak_x[0] < 0.5 * plain[0]  # along the weak direction it follows much less
    assert weak_x[1] > 0.7 * plain[1]  # along the strong one about as much as before
