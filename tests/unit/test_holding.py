"""The holding quantities (shared/contracts/holding.py) and the holding term of L_opt
(services/optimizer/engine/holding.py): known answers, every engine alike, and a scripted plant
on which the search prefers the grip shape that holds."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
from types import SimpleNamespace

import numpy as np
import pytest

from grasp_stabilizer.services.optimizer.engine import holding as hold_term
from grasp_stabilizer.services.optimizer.engine.core import GraspStabilizer, LOptObjective
from grasp_stabilizer.services.optimizer.engine.fused import available as fused_available
from grasp_stabilizer.services.optimizer.service.forecast import GripForecaster
from grasp_stabilizer.shared.contracts.codec import decode, encode
from grasp_stabilizer.shared.contracts.config import load_config
from grasp_stabilizer.shared.contracts.errors import ConfigError
from grasp_stabilizer.shared.contracts.holding import NAMES, HoldingLayout, band_margin, holding_band
from grasp_stabilizer.shared.contracts.msgs import GripForecast
from grasp_stabilizer.shared.model import grip
from grasp_stabilizer.shared.model.losses import l_opt
from grasp_stabilizer.shared.model.predictive_model import FoldedNetwork, ModelHeader
from grasp_stabilizer.shared.model.torch_model import fold
from tests.conftest import random_model

# three cells: two fingertips 30 mm either side of the grip point along the handle, beyond it
# (they push the tool towards the palm, -x), and the palm (pushing +x)
LAYOUT_MM = [[25.0, 30.0, 0.0], [25.0, -30.0, 0.0], [-16.0, 0.0, 0.0]]


def test_quantities_known_answers():
    lay = HoldingLayout(np.array(LAYOUT_MM))
    q = dict(zip(NAMES, lay.quantities([10.0, 10.0, 20.0])))
    # balanced: the fingertips' 20 N towards the palm meet the palm's 20 N; no moment; COP at 0
    assert q["net_x_n"] == pytest.approx(0.0, abs=1e-12) and q["net_z_n"] == pytest.approx(0.0, abs=1e-12)
    assert q["tilt_x_nm"] == pytest.approx(0.0, abs=1e-12) and q["tilt_z_nm"] == pytest.approx(0.0, abs=1e-12)
    assert q["cop_along_mm"] == pytest.approx(0.0, abs=1e-12)
    q = dict(zip(NAMES, lay.quantities([20.0, 0.0, 20.0])))
    # all the fingertips' force on the +y one: COP (20*30)/40 = 15 mm; net 0 across; the moment
    # about z is r x f = -y n_x f = -(0.03)(-1)(20) = 0.6 N m
    assert q["cop_along_mm"] == pytest.approx(15.0)
    assert q["net_x_n"] == pytest.approx(0.0, abs=1e-12)
    assert q["tilt_z_nm"] == pytest.approx(0.6)
    # an unbalanced squeeze: the palm pushes 10 N more than the fingertips; it would eject the tool (+x)
    assert dict(zip(NAMES, lay.quantities([10.0, 10.0, 30.0])))["net_x_n"] == pytest.approx(10.0)
    # a grip that touches nothing has its COP at the grip point
    assert lay.quantities(np.zeros(3))[0] == 0.0
    with pytest.raises(ValueError, match="the layout has 3"):
        lay.quantities(np.zeros(4))


def test_layout_is_checked_by_the_config():
    with pytest.raises(ConfigError, match="loadcell_pos_mm"):
        load_config(None, ["hand.n_loadcells=3", "hand.loadcell_pos_mm=[[0,0,0],[1,1,1]]"])
    with pytest.raises(ConfigError, match="holding_weight"):
        load_config(None, ["stabilizer.holding_weight=1"])  # the defaults declare no layout
    cfg = load_config(
        None, ["hand.n_loadcells=3", f"hand.loadcell_pos_mm={json.dumps(LAYOUT_MM)}", "stabilizer.holding_weight=1"]
    )
    assert HoldingLayout.from_config(cfg.hand).n_cells == 3


def _cfg(weight: float, **extra: object):
    sets = [
        "hand.n_muscles=2",
        "hand.n_loadcells=3",
        f"hand.loadcell_pos_mm={json.dumps(LAYOUT_MM)}",
        f"stabilizer.holding_weight={weight}",
        *(f"{k}={json.dumps(v)}" for k, v in extra.items()),
    ]
    return load_config(None, sets)


@pytest.mark.parametrize("weight_per", ["element", "step"])
def test_every_engine_computes_the_same_holding_term(weight_per):
    cfg = _cfg(3.0, **{"stabilizer.weight_per": weight_per})
    sc = cfg.stabilizer
    net = fold(random_model(cfg, seed=2), ModelHeader.from_config(cfg), "float64")
    rng = np.random.default_rng(0)
    s_keep = rng.uniform(0.2, 1.5, cfg.hand.contact_dim)
    s_t = s_keep + rng.normal(0, 0.1, cfg.hand.contact_dim)
    i_t = rng.normal(9.0, 0.3, cfg.hand.control_dim)
    U = rng.uniform(-0.5, 2.0, (6, cfg.model.horizon_T, 2))
    obj = LOptObjective.for_config(net, cfg, 6)
    assert obj.net is not net and obj.keep_map is not None
    obj.bind(s_t, i_t, s_keep)
    got = obj.evaluate(U.reshape(6, -1))
    pred = net.predict(s_t, i_t, U)  # (6, T, n_s)
    plain = l_opt(pred, s_keep, U, sc.c_loss, sc.c_min, sc.c_adj)
    if weight_per == "step":  # C_loss on a whole step whose summed deviation is below s_keep
        e = pred - s_keep
        step_w = np.where(e.sum(-1) < 0, sc.c_loss, 1.0)
        per_el = np.where(e < 0, sc.c_loss, 1.0)
        T = cfg.model.horizon_T
        plain = plain - np.einsum("bte,bte->b", per_el * e, e) / T + np.einsum("bt,bte,bte->b", step_w, e, e) / T
    R = hold_term.holding_rows(HoldingLayout.from_config(cfg.hand), 2)
    dev = (pred - s_keep) @ R.T / np.sqrt(cfg.model.horizon_T)  # the holding rows' deviation
    if weight_per == "element":
        want = plain + 3.0 * np.einsum("btk,btk->b", dev, dev)
    else:  # a step below s_keep weighs its holding rows as it weighs the step: 2 a^2 C_loss instead of 2 a^2
        below = ((pred - s_keep).sum(-1) < 0)[..., None]
        a2 = 3.0 / (sc.c_loss + 1.0)
        want = plain + np.einsum("btk,btk->b", dev * np.where(below, 2 * a2 * sc.c_loss, 2 * a2), dev)
    assert np.allclose(got, want, rtol=1e-10)
    # weight 0: the paper's objective, on the model itself
    assert LOptObjective.for_config(net, _cfg(0.0), 6).net is net
    # the input gradient stays exact with the holding rows in
    u = U[0].ravel().copy()
    obj = LOptObjective.for_config(net, cfg, len(u))
    obj.bind(s_t, i_t, s_keep)
    obj.evaluate(u[None].copy())
    g = obj.gradient(0).copy()
    E = np.eye(len(u)) * 1e-6
    assert np.allclose(g, (obj.evaluate(u + E) - obj.evaluate(u - E)) / 2e-6, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("weight_per", ["element", "step"])
def test_fused_and_torch_steps_match_numpy_with_the_holding_term(weight_per):
    cfg = _cfg(5.0, **{"stabilizer.weight_per": weight_per})
    net = fold(random_model(cfg, seed=4), ModelHeader.from_config(cfg), "float32")
    rng = np.random.default_rng(3)
    s_keep = rng.uniform(0.2, 1.5, cfg.hand.contact_dim)
    s_t = s_keep + rng.normal(0, 0.1, cfg.hand.contact_dim)
    i_t = rng.normal(9.0, 0.3, cfg.hand.control_dim)
    plain = GraspStabilizer(
        net, cfg.model_copy(update={"stabilizer": cfg.stabilizer.model_copy(update={"cpu_kernel": "numpy"})}), rng=0
    )
    noise = plain.draw_noise()
    ref = plain.step(s_t, i_t, s_keep, np.zeros(2), noise=noise)
    if importlib.util.find_spec("numba") is not None:  # where numba is installed the kernel must run
        assert fused_available()[0], fused_available()[1]
        fused = GraspStabilizer(net, cfg, rng=0)
        assert fused.fused is not None and fused.fused.keep_map.shape == (2 + 3 + 8, 5)
        res = fused.step(s_t, i_t, s_keep, np.zeros(2), noise=noise)
        assert res.l_opt == pytest.approx(ref.l_opt, rel=1e-4)
        assert np.allclose(res.u_seq, ref.u_seq, atol=1e-4)
    pytest.importorskip("torch")
    from grasp_stabilizer.services.optimizer.service.factory import make_objective

    tcfg = cfg.model_copy(update={"stabilizer": cfg.stabilizer.model_copy(update={"device": "cpu"})})
    tor = GraspStabilizer(net, tcfg, rng=0, objective_factory=lambda b, c: make_objective(net, c, b))
    assert tor.torch_batch
    res = tor.step(s_t, i_t, s_keep, np.zeros(2), noise=noise)
    assert res.l_opt == pytest.approx(ref.l_opt, rel=1e-4)
    assert np.allclose(res.u_seq, ref.u_seq, atol=1e-4)


def _linear_plant(cfg, B: np.ndarray, s0: np.ndarray, eps: float = 1e-3) -> FoldedNetwork:
    """A scripted plant as a folded network: each predicted step is ``s0 + B u_t`` (to O(eps^2)):
    tanh layers run in their linear range (t = tanh(eps u) ~ eps u), the output divides eps out."""
    T, m = cfg.model.horizon_T, cfg.hand.n_muscles
    n_s = cfg.hand.contact_dim
    n_u = T * m
    header = SimpleNamespace(
        horizon_T=T,
        n_muscles=m,
        contact_dim=n_s,
        context_control_dim=cfg.hand.control_dim,
        plan_features=(),
        plan_dim=0,
        holding_band=None,
        grip_classifier=None,
        version="plant",
    )
    out = np.zeros((n_u, T * n_s))
    for t in range(T):
        out[t * m : (t + 1) * m, t * n_s : (t + 1) * n_s] = B.T / eps
    return FoldedNetwork(
        header=header,  # type: ignore[arg-type]
        A_si=np.zeros((n_s + cfg.hand.control_dim, n_u), np.float32),
        A_u=(eps * np.eye(n_u)).astype(np.float32),
        c_first=np.zeros(n_u, np.float32),
        hidden_AT=(np.eye(n_u, dtype=np.float32),),
        hidden_c=(np.zeros(n_u, np.float32),),
        out_AT=out.astype(np.float32),
        out_c=np.tile(s0, T).astype(np.float32),
    )


def test_the_search_prefers_the_grip_shape_that_holds():
    """A plant with a known answer: a stroke took load off the top fingertip (its cell 0.3 below
    s_keep) and the palm (0.2). Muscle 0 loads mostly the top fingertip, muscle 1 the bottom one;
    both load the palm a little. Restoring the cells alone (L_grasp, symmetric here: C_loss 1, no
    u penalties) squeezes muscle 0 until the fingertips push the tool into a palm that pushes back
    less, and tips it; with the holding term the search squeezes less with muscle 0 and gives
    with muscle 1, trading some of the cells' match for a grip whose net force and moment stay at
    s_keep's. The search finds each weighted least-squares optimum, and the holding deviation falls."""
    over = {"stabilizer.c_loss": 1.0, "stabilizer.c_min": 0.0, "stabilizer.c_adj": 0.0, "stabilizer.c_epoch": 60}
    B = np.zeros((5, 2))  # s = (F0, F1, C0, C1, C2); negative u squeezes
    B[2:, :] = -np.array([[1.0, 0.2], [0.2, 1.0], [0.2, 0.2]])
    s_keep = np.array([0.5, 0.5, 1.0, 1.0, 2.0])
    s0 = s_keep + np.array([0.0, 0.0, -0.3, 0.0, -0.2])
    d0 = s0 - s_keep
    R = hold_term.holding_rows(HoldingLayout(np.array(LAYOUT_MM)), 2)
    found, dev = {}, {}
    for w in (0.0, 20.0):
        cfg = _cfg(w, **over)
        net = _linear_plant(cfg, B, s0)
        stab = GraspStabilizer(net, cfg, rng=1)
        u_sent = np.zeros(2)
        for _ in range(3):  # a few steps: the shifted previous solution carries the search on
            res = stab.step(s0, np.zeros(cfg.hand.control_dim), s_keep, u_sent)
            u_sent = res.u_next
        u = res.u_seq[1:].mean(axis=0)  # the first step is the command already sent
        # the known answer: min ||d0 + B u||^2 + w ||R (d0 + B u)||^2
        A = np.vstack([B, np.sqrt(w) * R @ B]) if w else B
        b = np.concatenate([d0, np.sqrt(w) * R @ d0]) if w else d0
        u_star = np.linalg.lstsq(A, -b, rcond=None)[0]
        assert np.allclose(u, u_star, atol=0.02), (w, u, u_star)
        found[w] = u
        dev[w] = float(np.linalg.norm(R @ (d0 + B @ u)))
    assert np.all(np.abs(found[0.0] - found[20.0]) > 0.05)  # another shape ...
    assert dev[20.0] < 0.2 * dev[0.0]  # ... whose net force and moment stay near s_keep's


@pytest.mark.parametrize("hand", ["flexible", "myohand"])
def test_a_hands_declared_layout_is_where_its_cells_sit_at_the_grasp(hand):
    """The preset's layout (a literal in the hand's file) against the compiled hand grasping the
    hammer: each cell's site within 15 mm (the fingers settle differently on each tool)."""
    pytest.importorskip("mujoco")
    from grasp_stabilizer.services.sim_hand import hands

    if hand == "myohand":
        pytest.importorskip("myo_sim")
    from grasp_stabilizer.services.sim_hand.sim import HandSim

    declared = np.array(hands.preset(hand)["hand.loadcell_pos_mm"])
    sim = HandSim("hammer", None, 0, None, hand)
    sim.grasp()
    m, d = sim.m, sim.d
    Rh, ph = d.xmat[sim._hand_body].reshape(3, 3), d.xpos[sim._hand_body]
    sl = sim._c_slice
    cells = sorted((m.sensor_adr[i], m.sensor_objid[i]) for i in range(m.nsensor) if sl.start <= m.sensor_adr[i] < sl.stop)
    at_grasp = np.array([(Rh.T @ (d.site_xpos[site] - ph) - sim.hand.grip_point_hand) * 1e3 for _, site in cells])
    assert at_grasp.shape == declared.shape
    assert np.max(np.linalg.norm(at_grasp - declared, axis=1)) < 15.0


def test_the_band_is_where_the_recorded_quantities_moved_from_their_grasp():
    lay = HoldingLayout(np.array(LAYOUT_MM))
    # two episodes: the palm's cell alone moves, 0..10 N above its first reading and 0..4 N below
    e1 = np.column_stack([np.full(101, 10.0), np.full(101, 10.0), 20.0 + np.linspace(0.0, 10.0, 101)])
    e2 = np.column_stack([np.full(101, 5.0), np.full(101, 5.0), 10.0 - np.linspace(0.0, 4.0, 101)])
    band = holding_band(lay, [e1, e2], percentiles=(0.0, 100.0))
    assert band[0] == pytest.approx((-4.0, 10.0))  # net_x: the palm pushes +x
    assert band[1] == pytest.approx((0.0, 0.0)) and band[3] == pytest.approx((0.0, 0.0))
    assert holding_band(lay, []) is None
    # a band holds the grasp itself (0) even where the recordings drifted one way only
    assert holding_band(lay, [e1], percentiles=(0.0, 100.0))[0] == pytest.approx((0.0, 10.0))
    assert holding_band(lay, [e1[10:]], percentiles=(0.0, 100.0))[0][0] == 0.0
    # the margin: the share of its own side's edge a deviation uses
    assert band_margin([[5.0, 0, 0, 0]], [(-4.0, 10.0)] + [(-1.0, 1.0)] * 3) == pytest.approx(0.5)
    assert band_margin([[-6.0, 0, 0, 0]], [(-4.0, 10.0)] + [(-1.0, 1.0)] * 3) == pytest.approx(1.5)


def test_the_forecast_says_whether_the_predicted_grip_stays_in_its_band():
    """The scripted plant of the test above: under no command its prediction keeps the stroke's
    loss of load, and the forecast reads that off the predicted cells."""
    cfg = _cfg(0.0)
    B = np.zeros((5, 2))
    B[2:, :] = -np.array([[1.0, 0.2], [0.2, 1.0], [0.2, 0.2]])
    s_keep = np.array([0.5, 0.5, 1.0, 1.0, 2.0])
    s0 = s_keep + np.array([0.0, 0.0, -0.3, 0.0, -0.2])
    net = _linear_plant(cfg, B, s0)
    fc = GripForecaster.for_config(cfg)
    assert GripForecaster.for_config(load_config(None, [])) is None  # no layout, no forecast
    T = cfg.model.horizon_T
    u = np.zeros((T, 2))
    lay = HoldingLayout(np.array(LAYOUT_MM))
    want = lay.quantities(s0[2:] * 10.0)[1:] - lay.quantities(s_keep[2:] * 10.0)[1:]  # net_x = -(-3) + (-2) = +1 N
    assert want[0] == pytest.approx(1.0)
    uncal = fc.forecast(7, 1.4, net, s0, np.zeros(4), u, s_keep)
    assert uncal.holds is None and uncal.band is None and len(uncal.values) == T * len(NAMES)
    assert np.allclose(np.reshape(uncal.deviation, (T, 4)), want, atol=1e-3)
    for band, holds in (([(-2.0, 2.0)] * 4, True), ([(-0.5, 0.5)] * 4, False)):
        net_b = dataclasses.replace(net, header=SimpleNamespace(**{**vars(net.header), "holding_band": band, "version": "v"}))
        got = fc.forecast(7, 1.4, net_b, s0, np.zeros(4), u, s_keep)
        assert got.holds is holds and got.margin == pytest.approx(abs(want).max() / (2.0 if holds else 0.5), rel=1e-3)
        assert decode(encode(got), GripForecast) == got  # what the arm's side reads off the bus
    # a model with a classifier: its call, from the features of shared/model/grip.py, over the band's
    # (the reading now is +1 N of net_x from the grasp's, and the prediction stays there: no change)
    nf = len(grip.FEATURES)
    k = grip.FEATURES.index("from_grasp_net_x_n")
    for w, bias, p in ((0.0, -2.0, 1 / (1 + np.exp(2.0))), (3.0, -2.0, 1 / (1 + np.exp(-1.0)))):
        weights = [0.0] * nf
        weights[k] = w
        clf = grip.GripClassifier(
            horizon_T=T,
            slide_mm=1.0,
            turn_deg=15.0,
            mean=[0.0] * nf,
            std=[1.0] * nf,
            weights=weights,
            bias=bias,
            train_windows=100,
            train_held=0.5,
        )
        head = {**vars(net.header), "holding_band": [(-2.0, 2.0)] * 4, "grip_classifier": clf, "version": "v"}
        got = fc.forecast(7, 1.4, dataclasses.replace(net, header=SimpleNamespace(**head)), s0, np.zeros(4), u, s_keep)
        assert got.p_slip == pytest.approx(p, rel=1e-3) and got.holds is bool(p < 0.5) and got.margin is not None
        assert decode(encode(got), GripForecast) == got
