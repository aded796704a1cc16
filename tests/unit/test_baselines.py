"""The baselines: the reactive PI squeezes when the grip weakens; MPPI respects the same rules as
the stabilizer (limits, first step, budget) and improves on its warm start."""

import numpy as np
import pytest

from grasp_stabilizer.services.optimizer.controllers.mppi import MPPI
from grasp_stabilizer.services.optimizer.controllers.reactive import ReactiveGrip
from grasp_stabilizer.services.optimizer.engine.core import GraspStabilizer, StabilizerInputError
from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.model.predictive_model import ModelHeader
from grasp_stabilizer.shared.model.torch_model import fold
from tests.conftest import random_model


def test_reactive_squeezes_when_load_falls_and_eases_when_it_rises():
    cfg = build_config()
    pi = ReactiveGrip(cfg)
    keep = np.r_[np.full(4, 0.2), np.full(9, 0.5)]
    weak = keep.copy()
    weak[4:] -= 0.2
    u1 = pi.command(weak, keep)
    u2 = pi.command(weak, keep)
    assert np.all(u1 < 0) and np.all(u2 < u1)  # tighter, and tighter still as the error persists
    assert np.ptp(u1) == 0  # one common tightening
    pi.reset()
    strong = keep.copy()
    strong[4:] += 0.2
    assert np.all(pi.command(strong, keep) > 0)
    pi.reset()
    for _ in range(500):  # saturates at u_min without winding up
        u = pi.command(weak - 1.0, keep)
    assert np.allclose(u, cfg.limits.u_min)
    # no wind-up: once the error is gone the output leaves the limit at once
    assert np.all(pi.command(keep, keep) > cfg.limits.u_min + 0.1)
    with pytest.raises(StabilizerInputError):
        pi.command(np.full(13, np.nan), keep)


def test_mppi_keeps_the_rules_and_the_budget(state):
    cfg = build_config()
    s_t, i_t, s_keep = state
    net = fold(random_model(cfg, 4), ModelHeader.from_config(cfg), "float32")
    mppi = MPPI(net, cfg, rng=0)
    stab = GraspStabilizer(net, cfg, rng=0)
    u_sent = np.array([0.3, -0.2, 0.5, 0.0])
    for _ in range(3):
        r = mppi.step(s_t, i_t, s_keep, u_sent=u_sent)
        assert np.allclose(r.u_seq[0], u_sent) and np.array_equal(r.u_next, r.u_seq[1])
        assert r.u_seq.min() >= cfg.limits.u_min - 1e-6 and r.u_seq.max() <= cfg.limits.u_max + 1e-6
        assert r.l_opt <= r.l_opt_initial + 1e-6
        u_sent = r.u_next
    s = stab.step(s_t, i_t, s_keep)
    stab_rows = s.rows_evaluated
    assert r.info["candidates"] <= stab_rows + 10  # the same order of compute per step
    a = MPPI(net, cfg, rng=5).step(s_t, i_t, s_keep)
    b = MPPI(net, cfg, rng=5).step(s_t, i_t, s_keep)
    assert np.array_equal(a.u_seq, b.u_seq)
    assert s.l_opt < s.l_opt_initial


# --- the baselines a user would script ----------------------------------------------------------------
def test_firm_shaped_squeezes_each_channel_its_own_level():
    from grasp_stabilizer.services.optimizer.controllers.firm_shaped import FirmShaped
    from grasp_stabilizer.shared.contracts.errors import ConfigError

    cfg = build_config(overrides={"controllers.firm-shaped.levels_mm": [1.0, 2.0, 3.0, 5.0]})
    u = FirmShaped(cfg).step(None, None, None).u_next
    assert u == pytest.approx([-0.1, -0.2, -0.3, -0.5])  # mm/10, tighter is negative
    assert FirmShaped(build_config()).step(None, None, None).u_next == pytest.approx([-0.4] * 4)  # uniform 4 mm
    with pytest.raises(ConfigError, match="levels_mm: 3 levels for the hand's 4 channels"):
        FirmShaped(build_config(overrides={"controllers.firm-shaped.levels_mm": [1.0, 2.0, 3.0]}))


def test_load_coupled_follows_the_planned_amplitude_at_its_margin():
    from grasp_stabilizer.services.optimizer.controllers.load_coupled import LoadCoupled

    cfg = build_config(overrides={"controllers.load-coupled.work_mm": 3.0, "controllers.load-coupled.margin": 0.2})
    c = LoadCoupled(cfg)
    mm = lambda: -10.0 * float(c.step(None, None, None).u_next[0])  # noqa: E731
    assert mm() == pytest.approx(3.6)  # no plan: the work level with its margin
    rows = np.zeros((10, 2))
    c.set_plan(rows)
    assert mm() == pytest.approx(0.0)  # at rest
    rows[2:, 0] = 0.05  # a stroke announced within the lead: the reference amplitude
    c.set_plan(rows)
    assert mm() == pytest.approx(3.6)
    rows[2:, 0] = 0.025  # half the amplitude, half the squeeze's rise
    c.set_plan(rows)
    assert mm() == pytest.approx(1.8)
    rows[2:, 0] = 0.5  # ten times: capped at max_scale (5.4 mm), and never past u_min (5 mm)
    c.set_plan(rows)
    assert mm() == pytest.approx(5.0)
    c2 = LoadCoupled(build_config(overrides={"controllers.load-coupled.work_mm": 2.0, "controllers.load-coupled.margin": 0.0}))
    c2.set_plan(np.full((10, 2), 0.05))  # the first stroke: the reference
    c2.step(None, None, None)
    c2.set_plan(np.full((10, 2), 0.5))
    assert -10.0 * float(c2.step(None, None, None).u_next[0]) == pytest.approx(3.0)  # 2 mm x the cap of 1.5
    far = np.zeros((10, 2))
    far[8:, 0] = 0.05  # beyond the lead (0.6 s = 3 steps, +1): still at rest
    c.set_plan(far)
    assert mm() == pytest.approx(0.0)
