"""The baselines: the reactive PI squeezes when the grip weakens; MPPI respects the same rules as
the stabilizer (limits, first step, budget) and improves on its warm start."""

import numpy as np
import pytest

from grasp_stabilizer.services.optimizer.controllers.mppi import MPPI
from grasp_stabilizer.services.optimizer.controllers.reactive import ReactiveGrip
from grasp_stabilizer.services.optimizer.engine.core import GraspStabilizer, StabilizerInputError
from grasp_stabilizer.shared.config import build_config
from grasp_stabilizer.shared.predictive_model import ModelHeader
from grasp_stabilizer.shared.torch_model import fold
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
