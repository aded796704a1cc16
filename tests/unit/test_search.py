"""Random search: Variable Search's step follows |sin(C_time t)|, Constant Search's is C_rand."""

import numpy as np
import pytest

from grasp_stabilizer.services.search_collector.core import RandomSearch
from grasp_stabilizer.shared.contracts.config import build_config


def _steps(mode, n=400, seeds=range(60), wide=True):
    # wide limits so that clipping never hides the step size
    over = [f"search.mode={mode}"] + (["limits.u_min_mm=-1000", "limits.u_max_mm=1000"] if wide else [])
    cfg = build_config(overrides=over)
    runs = []
    for seed in seeds:
        rs = RandomSearch(cfg.search, cfg.limits, 4, seed=seed)
        u = np.array([rs.next() for _ in range(n)])
        runs.append(np.abs(np.diff(np.vstack([np.zeros(4), u]), axis=0)))
    return cfg, np.stack(runs)  # (seeds, n, 4)


def test_variable_search_step_size_follows_abs_sin():
    cfg, steps = _steps("variable")
    t = np.arange(steps.shape[1])
    bound = cfg.search.c_rand * np.abs(np.sin(cfg.search.c_time_per_step * t))
    assert np.all(steps <= bound[None, :, None] + 1e-12)
    # the largest observed step over many draws approaches the bound, and the mean is half of it
    observed_max = steps.max(axis=(0, 2))
    # (240 uniform draws per step: P(max < 0.95 bound) = 0.95**240 ~ 5e-6 per step)
    assert np.all(observed_max >= 0.95 * bound)
    # within the bound the step is uniform: |du| / bound averages 1/2 (96k draws: sigma ~ 0.001)
    live = bound > 0.05 * cfg.search.c_rand
    assert (steps[:, live] / bound[None, live, None]).mean() == pytest.approx(0.5, abs=0.01)
    # quiet phases exist: near t = pi / C_time the command barely moves
    quiet = int(round(np.pi / cfg.search.c_time_per_step))
    assert steps[:, quiet].max() < 0.01 * cfg.search.c_rand


def test_constant_search_always_moves_by_up_to_c_rand():
    cfg, steps = _steps("constant")
    assert np.all(steps <= cfg.search.c_rand + 1e-12)
    assert steps.max() > 0.99 * cfg.search.c_rand
    assert steps.mean() / cfg.search.c_rand == pytest.approx(0.5, abs=0.01)


def test_search_is_clipped_and_seeded():
    cfg = build_config()
    a = RandomSearch(cfg.search, cfg.limits, 4, seed=3)
    b = RandomSearch(cfg.search, cfg.limits, 4, seed=3)
    c = RandomSearch(cfg.search, cfg.limits, 4, seed=4)
    ua = np.array([a.next() for _ in range(900)])
    ub = np.array([b.next() for _ in range(900)])
    uc = np.array([c.next() for _ in range(900)])
    assert np.array_equal(ua, ub) and not np.array_equal(ua, uc)
    assert ua.min() >= cfg.limits.u_min and ua.max() <= cfg.limits.u_max
    assert ua.min() == pytest.approx(cfg.limits.u_min) or ua.max() == pytest.approx(cfg.limits.u_max)
