"""The sim backends through the registry (drivers/sim/sim_imu.py, sim_camera.py, uri.py)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers.errors import DriverError
from drivers.registry import open_camera, open_imu
from drivers.sim.scenario import load
from drivers.sim.uri import SCENARIO_DIR
from edge.types import SEGMENTS, Frame, ImuSample


def test_imu_backend_yields_all_nodes_in_time_order() -> None:
    with open_imu("imu+sim://short_test?realtime=0") as d:
        got: list[ImuSample] = []
        while batch := d.read(0.1):
            got.extend(batch)
        assert d.exhausted
    assert {s.node for s in got} == set(SEGMENTS)
    t = np.array([s.t_sample_ns for s in got])
    assert np.all(np.diff(t) >= 0)
    per = [s for s in got if s.node == "left_forearm"]
    assert len(per) == pytest.approx(4.0 * 225, abs=2)
    s0 = per[0]
    assert s0.t_recv_ns > s0.t_sample_ns
    sc = load(SCENARIO_DIR / "short_test.toml").imu.scales()
    assert np.allclose(s0.acc_mps2, np.array(s0.acc_raw) * sc.acc_mps2_per_lsb)
    assert [s.seq for s in per[:3]] == [0, 1, 2]


def test_one_node_in_real_time() -> None:
    with open_imu("imu+sim://short_test#torso") as d:
        t0 = time.monotonic()
        got: list[ImuSample] = []
        while time.monotonic() - t0 < 0.6:
            got.extend(d.read(0.05))
        now = time.monotonic_ns()
    assert got and all(s.node == "torso" for s in got)
    assert all(s.t_recv_ns <= now for s in got)  # nothing delivered before its time
    assert len(got) < 0.8 * 225  # real time, not as fast as possible


def test_camera_backend_frames_and_truth() -> None:
    with open_camera("cam+sim://short_test?realtime=0") as c:
        f = c.read(1.0)
        assert isinstance(f, Frame) and f.image.shape == (576, 720, 3)
        g = c.read(1.0)
        assert g is not None and g.seq == f.seq + 1
        assert g.t_sample_ns - f.t_sample_ns == 40_000_000  # 25 fps
        assert c.last_truth is not None and c.last_truth.index == 1


def test_bad_uris_explain_themselves() -> None:
    with pytest.raises(DriverError, match="shipped"):
        open_imu("imu+sim://no_such_scenario")
    with pytest.raises(DriverError, match="segment"):
        open_imu("imu+sim://short_test#left_knee")
    with pytest.raises(DriverError, match="accepted"):
        open_camera("cam+sim://short_test?fps=3")
