import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge import quat

finite = st.floats(-1.0, 1.0, allow_nan=False)


def rand_quat(rng: np.random.Generator, n: int) -> np.ndarray:
    return quat.normalize(rng.normal(size=(n, 4)))


def test_scalar_first_and_hamilton_convention() -> None:
    # 90 deg about z maps x to y (right-handed, v_world = q v q*).
    q = quat.from_axis_angle([0, 0, 1], np.pi / 2)
    assert q[0] == pytest.approx(np.cos(np.pi / 4))
    np.testing.assert_allclose(quat.rotate(q, [1, 0, 0]), [0, 1, 0], atol=1e-12)
    # Hamilton: i*j = k.
    i, j, k = np.eye(4)[1], np.eye(4)[2], np.eye(4)[3]
    np.testing.assert_allclose(quat.mul(i, j), k)


def test_mul_composes_rotations_like_matrices() -> None:
    rng = np.random.default_rng(1)
    p, q = rand_quat(rng, 50), rand_quat(rng, 50)
    np.testing.assert_allclose(
        quat.to_matrix(quat.mul(p, q)), quat.to_matrix(p) @ quat.to_matrix(q), atol=1e-12
    )


def test_matrix_round_trip_and_rotvec_round_trip() -> None:
    rng = np.random.default_rng(2)
    q = quat.canonical(rand_quat(rng, 200))
    np.testing.assert_allclose(quat.from_matrix(quat.to_matrix(q)), q, atol=1e-10)
    np.testing.assert_allclose(quat.canonical(quat.from_rotvec(quat.to_rotvec(q))), q, atol=1e-10)


def test_small_rotvec_is_exact() -> None:
    rv = np.array([1e-10, -2e-10, 3e-10])
    np.testing.assert_allclose(quat.to_rotvec(quat.from_rotvec(rv)), rv, rtol=1e-6)


def test_from_two_vectors_including_antiparallel() -> None:
    for a, b in [([1, 0, 0], [0, 0, 1]), ([0, 0, 1], [0, 0, -1]), ([1, 2, 3], [-1, -2, -3])]:
        q = quat.from_two_vectors(a, b)
        bn = np.asarray(b, float) / np.linalg.norm(b)
        np.testing.assert_allclose(quat.rotate(q, np.asarray(a, float) / np.linalg.norm(a)), bn,
                                   atol=1e-9)


@settings(max_examples=50, deadline=None)
@given(st.lists(finite, min_size=4, max_size=4), st.floats(0.0, 1.0))
def test_slerp_endpoints_and_angle(raw: list[float], t: float) -> None:
    if np.linalg.norm(raw) < 1e-3:
        return
    q = quat.normalize(raw)
    s = quat.slerp(quat.IDENTITY, q, t)
    assert quat.angle(s) == pytest.approx(t * quat.angle(q), abs=1e-7)


def test_yaw_of_heading_rotation() -> None:
    assert quat.yaw(quat.from_axis_angle([0, 0, 1], 0.7)) == pytest.approx(0.7)
