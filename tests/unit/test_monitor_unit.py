"""Monitoring never gets in the way: off costs nothing, an unreachable viewer is one warning,
a full queue drops monitoring data (counted) instead of blocking."""

import logging
import time

from grasp_stabilizer.apps.system import free_port
from grasp_stabilizer.shared.monitor import Monitor, MonitorConfig


def test_off_is_a_no_op_and_imports_nothing():
    m = Monitor(MonitorConfig(), "x")
    m.scalars("a", [1.0, 2.0], 1, 0.2)
    m.close()
    assert not m.enabled and m.rec is None and m.logged == 0


def test_unreachable_viewer_warns_once_and_falls_back_to_the_file(tmp_path, caplog):
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"  # nothing listens there
    with caplog.at_level(logging.WARNING, logger="grasp.monitor"):
        only_viewer = Monitor(MonitorConfig(sink="grpc", url=url), "x")
        t0 = time.perf_counter()
        for k in range(1000):
            only_viewer.scalars("a", [float(k)], k)
        assert time.perf_counter() - t0 < 0.5  # the caller never waits on the dead viewer
        only_viewer.close()
        both = Monitor(MonitorConfig(sink="file", path=str(tmp_path / "r.rrd"), url=url), "x")
        both.scalars("a", [1.0], 0)
        both.close()
    warnings = [r for r in caplog.records if "unreachable" in r.getMessage()]
    assert len(warnings) == 2 and "until it comes up" in warnings[0].getMessage() and "file only" in warnings[1].getMessage()
    assert only_viewer.dropped == 1000 and only_viewer.logged == 0 and not only_viewer.attached_late  # dropped, not buffered
    assert both.logged == 1 and (tmp_path / "r.x.rrd").stat().st_size > 0


def test_a_full_queue_drops_and_counts_instead_of_blocking(tmp_path):
    m = Monitor(MonitorConfig(sink="file", path=str(tmp_path / "q.rrd"), queue_size=16), "x")
    slow = lambda rr, rec: time.sleep(0.05)  # noqa: E731  a worker that cannot keep up
    t0 = time.perf_counter()
    for _ in range(200):
        m.submit(slow)
    assert time.perf_counter() - t0 < 0.5
    m.close()
    assert m.dropped > 100 and m.logged + m.dropped == 200


def test_scene_quaternions_match_mujoco():
    import mujoco
    import numpy as np

    from grasp_stabilizer.services.sim_hand.viz import _quats_xyzw

    rng = np.random.default_rng(0)
    for _ in range(200):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, q)
        got, want = _quats_xyzw(mat.reshape(1, 3, 3))[0], np.array([q[1], q[2], q[3], q[0]])
        assert np.allclose(got, want) or np.allclose(got, -want)
