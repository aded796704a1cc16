"""The optimizer node on an in-memory bus: hot swap only of valid models, commands tagged with
their state's step and model, stale states skipped."""

import threading
import time

import numpy as np
import pytest

from grasp_stabilizer.services.optimizer.service import node
from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.contracts.msgs import Command, HandState, ModelAnnouncement, ModelReply, OptimizerQuery
from grasp_stabilizer.shared.model.predictive_model import ModelHeader
from grasp_stabilizer.shared.model.torch_model import save_model
from grasp_stabilizer.shared.runtime.bus import InMemoryBus, wait_for
from tests.conftest import random_model


@pytest.fixture
def served(tmp_path):
    cfg = build_config()
    other = build_config(overrides=["hand.n_loadcells=5"])
    files = {}
    for version, c in (("v1", cfg), ("v2-bad-dims", other)):
        files[version] = save_model(
            tmp_path / f"{version}.safetensors", random_model(c), ModelHeader.from_config(c, version=version)
        ).read_bytes()
    files["v3-garbage"] = b"definitely not safetensors"
    return cfg, files


def _status(bus):
    return bus.query("optimizer/status", OptimizerQuery())


@pytest.mark.fault
def test_hot_swap_refuses_bad_models_and_keeps_the_old_one(served):
    cfg, files = served
    bus = InMemoryBus()
    bus.queryable("model/get", lambda q: ModelReply(ok=q.version in files, version=q.version, artifact=files.get(q.version, b"")))
    stop = threading.Event()
    close = node.start(bus, cfg, stop)
    try:
        bus.publish("model/announce", ModelAnnouncement(version="v1", data_id="d", test_loss=0.1))
        wait_for(lambda: _status(bus).model_version == "v1", 10, "model v1 in use")
        for bad in ("v2-bad-dims", "v3-garbage"):
            before = _status(bus).refused_models
            bus.publish("model/announce", ModelAnnouncement(version=bad, data_id="d", test_loss=0.1))
            wait_for(lambda: _status(bus).refused_models == before + 1, 10, f"{bad} refused")
            assert _status(bus).model_version == "v1"

        got: list[Command] = []
        ev = threading.Event()
        bus.subscribe("hand/command", lambda c: (got.append(c), ev.set()))
        rng = np.random.default_rng(0)
        s_keep = rng.uniform(0.2, 1.5, 13).tolist()
        st = HandState(
            step=42, hand_time_s=8.4, s=s_keep, i=[9.0] * 8, u_applied=[0.0] * 4, mode="stabilize", s_keep=s_keep, keep_id=1
        )
        bus.publish("hand/state", st)
        assert ev.wait(10)
        c = got[0]
        assert c.step == 42 and c.controller == "optimizer" and c.model_version == "v1"
        assert all(cfg.limits.u_min <= x <= cfg.limits.u_max for x in c.u)
        # states in hold mode, or before s_keep, get no command
        ev.clear()
        bus.publish("hand/state", st.model_copy(update={"step": 43, "mode": "hold"}))
        bus.publish("hand/state", st.model_copy(update={"step": 44, "s_keep": None}))
        assert not ev.wait(0.5)
    finally:
        close()
        bus.close()


def test_stale_states_are_skipped_not_queued(served):
    cfg, files = served
    bus = InMemoryBus()
    bus.queryable("model/get", lambda q: ModelReply(ok=True, version="v1", artifact=files["v1"]))
    stop = threading.Event()
    close = node.start(bus, cfg, stop)
    try:
        bus.declare_alive("trainer")  # a trainer appears: the optimizer asks it for its latest model
        wait_for(lambda: _status(bus).model_version == "v1", 10, "model loaded when the trainer came up")
        steps: list[int] = []
        bus.subscribe("hand/command", lambda c: steps.append(c.step))
        s = [0.5] * 13
        for k in range(200):  # a burst far faster than one optimisation each
            bus.publish(
                "hand/state",
                HandState(
                    step=k, hand_time_s=k * 0.2, s=s, i=[9.0] * 8, u_applied=[0.0] * 4, mode="stabilize", s_keep=s, keep_id=1
                ),
            )
        wait_for(lambda: 199 in steps, 10, "the newest state answered")
        assert steps == sorted(steps) and len(steps) < 200 and _status(bus).skipped > 0
    finally:
        close()
        bus.close()


def _commands_for_trial(bus, keep_id, n=3):
    """Publish ``n`` stabilize states of trial ``keep_id`` one at a time; the commands' u."""
    got: list[Command] = []
    cv = threading.Condition()

    def on_cmd(c):
        with cv:
            got.append(c)
            cv.notify_all()

    sub = bus.subscribe("hand/command", on_cmd)
    s_keep = [0.6] * 13
    try:
        for k in range(n):
            s = [0.6 - 0.05 * k] * 13
            bus.publish(
                "hand/state",
                HandState(
                    step=100 * keep_id + k,
                    hand_time_s=k * 0.2,
                    s=s,
                    i=[9.0] * 8,
                    u_applied=[0.0] * 4,
                    mode="stabilize",
                    s_keep=s_keep,
                    keep_id=keep_id,
                ),
            )
            with cv:
                assert cv.wait_for(lambda: len(got) == k + 1, timeout=10), f"no command for step {k}"
    finally:
        sub.undeclare()
    return got


def test_control_picks_algorithm_model_and_seed(served):
    from grasp_stabilizer.shared.contracts.msgs import OptimizerControl

    cfg, files = served
    files = {**files, "v4": files["v1"]}
    bus = InMemoryBus()
    bus.queryable(
        "model/get",
        lambda q: ModelReply(
            ok=q.version in files, error=f"no model {q.version!r}", version=q.version, artifact=files.get(q.version, b"")
        ),
    )
    stop = threading.Event()
    close = node.start(bus, cfg, stop)
    try:
        # reactive needs no model: it commands at once, one value for every muscle
        rep = bus.query("optimizer/control", OptimizerControl(algorithm="reactive"))
        assert rep.ok and rep.algorithm == "reactive"
        cmds = _commands_for_trial(bus, keep_id=1)
        assert all(len(set(c.u)) == 1 and c.model_version == "" for c in cmds)

        bus.query("optimizer/control", OptimizerControl(algorithm="stabilizer", model_version="v1", seed=5))
        wait_for(lambda: _status(bus).model_version == "v1", 10, "v1 pinned")
        a = [c.u for c in _commands_for_trial(bus, keep_id=2)]
        b = [c.u for c in _commands_for_trial(bus, keep_id=3)]
        assert a == b  # every trial restarts from the seed: same states, same commands
        bus.query("optimizer/control", OptimizerControl(seed=6))
        assert [c.u for c in _commands_for_trial(bus, keep_id=4)] != a

        # a pinned model is not swapped for an announced one
        bus.publish("model/announce", ModelAnnouncement(version="v4", data_id="d", test_loss=0.1))
        bus.query("optimizer/control", OptimizerControl(algorithm="mppi", seed=5))
        cmds = _commands_for_trial(bus, keep_id=5)
        assert _status(bus).algorithm == "mppi" and all(c.model_version == "v1" for c in cmds)

        # a model that does not exist: the old one stays, the status says why
        bus.query("optimizer/control", OptimizerControl(model_version="nope"))
        wait_for(lambda: "nope" in _status(bus).error, 10, "the missing model reported")
        assert _status(bus).model_version == "v1"
    finally:
        close()
        bus.close()


def test_one_optimizer_serves_several_hands_each_on_its_own_keys(served):
    """Three hands (the home hand and two more) through one node: each hand's commands on its own
    prefix, equal to what a single-hand optimizer gives it; per-hand seed and status; a refused
    state on one hand leaves the others answered; a hand with its own trainer takes its models."""
    from grasp_stabilizer.shared.contracts.msgs import OptimizerControl

    cfg, files = served
    home = InMemoryBus("grasp/h0/")
    home.queryable("model/get", lambda q: ModelReply(ok=True, version="v1", artifact=files["v1"]))
    multi = cfg.model_copy(update={"optimizer": cfg.optimizer.model_copy(update={"hands": ("h0", "h1", "h2")})})
    stop = threading.Event()
    close = node.start(home, multi, stop)
    views = {h: home.view(h) for h in ("h0", "h1", "h2")}
    try:
        # its token on every other served prefix (the home hand's is run_service's, as for any service)
        assert all("optimizer" in views[h].alive() for h in ("h1", "h2"))
        home.declare_alive("trainer")
        for h, v in views.items():
            wait_for(lambda v=v: _status(v).model_version == "v1", 10, f"{h} uses the home trainer's model")
            assert _status(v).hands == ["h0", "h1", "h2"]
        views["h2"].query("optimizer/control", OptimizerControl(seed=9))
        got = {h: [c.u for c in _commands_for_trial(v, keep_id=7)] for h, v in views.items()}
        assert got["h0"] == got["h1"] != got["h2"]  # same seed, same states: same commands; h2 has its own seed
        assert _status(views["h1"]).steps == 3 and _status(views["h2"]).seed == 9

        # alone: a single-hand optimizer on the same model and seed gives the same commands
        solo_bus = InMemoryBus("grasp/solo/")
        solo_bus.queryable("model/get", lambda q: ModelReply(ok=True, version="v1", artifact=files["v1"]))
        solo_stop = threading.Event()
        solo = node.start(solo_bus, cfg, solo_stop)
        try:
            solo_bus.declare_alive("trainer")
            wait_for(lambda: _status(solo_bus).model_version == "v1", 10, "solo model")
            assert [c.u for c in _commands_for_trial(solo_bus, keep_id=7)] == got["h0"]
        finally:
            solo()

        # a hand whose state is refused gets no command; the others' go out
        cmds: dict[str, list[Command]] = {h: [] for h in views}
        for h, v in views.items():
            v.subscribe("hand/command", lambda c, h=h: cmds[h].append(c))
        s = [0.5] * 13
        good = HandState(step=900, hand_time_s=1.0, s=s, i=[9.0] * 8, u_applied=[0.0] * 4, mode="stabilize", s_keep=s, keep_id=8)
        views["h1"].publish("hand/state", good.model_copy(update={"s_keep": [0.5] * 12}))  # wrong size: refused by the stabilizer
        views["h0"].publish("hand/state", good)
        views["h2"].publish("hand/state", good)
        wait_for(lambda: cmds["h0"] and cmds["h2"], 10, "h0 and h2 answered")
        assert not cmds["h1"]

        # h1's own trainer comes up: its models come from there from now on
        views["h1"].queryable("model/get", lambda q: ModelReply(ok=True, version="own-v1", artifact=files["v1"]))
        views["h1"].declare_alive("trainer")
        wait_for(lambda: _status(views["h1"]).model_version == "own-v1", 10, "h1 on its own trainer's model")
        assert _status(views["h0"]).model_version == "v1"
    finally:
        close()
        home.close()


class Exploding:
    """A plug-in controller with a bug: it raises on every step."""

    def __init__(self, cfg):  # type: ignore[no-untyped-def]
        self.cfg = cfg

    def reset(self) -> None:
        pass

    def step(self, s_t, i_t, s_keep, u_sent=None):  # type: ignore[no-untyped-def]
        raise RuntimeError("a bug in a plug-in")


def _exploding_registered() -> None:
    from grasp_stabilizer.shared.contracts import controllers

    if "exploding" not in controllers.names():
        controllers.register(
            controllers.ControllerSpec(
                "exploding", f"{__name__}:Exploding", "raises on every step (a test plug-in)", needs_model=False, timed=False
            )
        )


def test_a_plug_in_that_raises_fails_its_own_hand_alone(served):
    """Two hands through one optimizer: h1 runs a plug-in that raises on every step. h0's commands
    are the ones it gets alone (the batching path's promise); h1 gets none, its failures counted."""
    from grasp_stabilizer.shared.contracts.msgs import OptimizerControl

    _exploding_registered()
    cfg, files = served
    home = InMemoryBus("grasp/h0/")
    home.queryable("model/get", lambda q: ModelReply(ok=True, version="v1", artifact=files["v1"]))
    multi = cfg.model_copy(update={"optimizer": cfg.optimizer.model_copy(update={"hands": ("h0", "h1")})})
    stop = threading.Event()
    close = node.start(home, multi, stop)
    views = {h: home.view(h) for h in ("h0", "h1")}
    try:
        home.declare_alive("trainer")
        for v in views.values():
            wait_for(lambda v=v: _status(v).model_version == "v1", 10, "the model in use")
        assert views["h1"].query("optimizer/control", OptimizerControl(algorithm="exploding")).ok
        cmds: list[Command] = []
        views["h1"].subscribe("hand/command", cmds.append)
        s = [0.5] * 13
        for k in range(3):  # one state at a time (a stale state is skipped, never queued)
            views["h1"].publish(
                "hand/state",
                HandState(
                    step=k, hand_time_s=k * 0.2, s=s, i=[9.0] * 8, u_applied=[0.0] * 4, mode="stabilize", s_keep=s, keep_id=7
                ),
            )
            wait_for(lambda k=k: _status(views["h1"]).step_errors == k + 1, 10, f"h1's failure {k + 1} counted")
        got = [c.u for c in _commands_for_trial(views["h0"], keep_id=7)]
        assert not cmds and _status(views["h1"]).steps == 0 and _status(views["h0"]).step_errors == 0

        solo_bus = InMemoryBus("grasp/solo/")
        solo_bus.queryable("model/get", lambda q: ModelReply(ok=True, version="v1", artifact=files["v1"]))
        solo = node.start(solo_bus, cfg, threading.Event())
        try:
            solo_bus.declare_alive("trainer")
            wait_for(lambda: _status(solo_bus).model_version == "v1", 10, "solo model")
            assert [c.u for c in _commands_for_trial(solo_bus, keep_id=7)] == got
        finally:
            solo()
    finally:
        close()
        home.close()


def test_a_controls_bad_or_moved_settings_are_refused_with_the_field_named(served):
    """optimizer/control with settings that do not validate is refused at once (the field named),
    and the controller in use is unchanged; good settings are taken."""
    from grasp_stabilizer.shared.contracts.msgs import OptimizerControl

    cfg, _ = served
    bus = InMemoryBus()
    stop = threading.Event()
    close = node.start(bus, cfg, stop)
    try:
        for bad, why in (
            ({"controllers.firm.squeeze_mm": 50.0}, "controllers.firm.squeeze_mm: Input should be less than or equal to 20"),
            ({"baselines.firm_squeeze_mm": 2.0}, "baselines.firm_squeeze_mm is now controllers.firm.squeeze_mm"),
        ):
            rep = bus.query("optimizer/control", OptimizerControl(algorithm="firm", settings=bad))
            assert not rep.ok and why in rep.error, rep.error
            assert _status(bus).algorithm == "stabilizer"  # nothing taken
        rep = bus.query("optimizer/control", OptimizerControl(algorithm="firm", settings={"controllers.firm.squeeze_mm": 2.0}))
        assert rep.ok and rep.algorithm == "firm"
    finally:
        stop.set()
        close()


def test_a_model_announced_mid_trial_leaves_a_controller_that_uses_none_as_it_is(served):
    """A trainer's announcement reaches every hand that takes its models; a model-free controller
    (``reactive``: a PI loop, with state) must go on as it is, not be rebuilt mid-trial - else its
    commands would depend on when another hand's training ended."""
    from grasp_stabilizer.shared.contracts.msgs import OptimizerControl

    cfg, files = served

    def commands(announce_at: int | None) -> dict[int, list[float]]:
        bus = InMemoryBus()
        bus.queryable(
            "model/get", lambda q: ModelReply(ok=q.version in files, version=q.version, artifact=files.get(q.version, b""))
        )
        stop = threading.Event()
        close = node.start(bus, cfg, stop)
        got: dict[int, list[float]] = {}
        cv = threading.Condition()

        def on_cmd(c: Command) -> None:
            with cv:
                got[c.step] = list(c.u)
                cv.notify_all()

        try:
            assert bus.query("optimizer/control", OptimizerControl(algorithm="reactive", seed=1)).ok
            bus.subscribe("hand/command", on_cmd)
            s_keep = np.random.default_rng(0).uniform(0.2, 1.5, 13)
            for k in range(12):
                if k == announce_at:
                    bus.publish("model/announce", ModelAnnouncement(version="v1", data_id="d", test_loss=0.1))
                    wait_for(lambda: _status(bus).model_version == "v1", 10, "model v1 taken")
                s = s_keep * (1.0 - 0.04 * k)  # the grip's load falls: the PI's integral grows
                st = HandState(
                    step=100 + k,
                    hand_time_s=20.0 + 0.2 * k,
                    s=s.tolist(),
                    i=[9.0] * 8,
                    u_applied=got.get(99 + k, [0.0] * 4),
                    mode="stabilize",
                    s_keep=s_keep.tolist(),
                    keep_id=1,
                )
                bus.publish("hand/state", st)
                with cv:
                    assert cv.wait_for(lambda: 100 + k in got, 10), f"no command for step {100 + k}"
            return got
        finally:
            close()
            bus.close()

    alone = commands(None)
    assert len({tuple(u) for u in alone.values()}) > 2  # the PI moved: its state matters
    assert commands(6) == alone


def test_a_calibrated_classifier_makes_the_forecasts_call_until_the_controller_changes(tmp_path):
    """optimizer/control's grip_classifier: the forecast's call for the algorithm and model it came
    with (here a constant "it will slip"); a request naming another algorithm drops it."""
    import json

    from grasp_stabilizer.services.sim_hand import hands
    from grasp_stabilizer.shared.contracts.config import load_config
    from grasp_stabilizer.shared.contracts.msgs import GripForecast, OptimizerControl
    from grasp_stabilizer.shared.model import grip

    cfg = load_config(None, [f"{k}={json.dumps(v)}" for k, v in hands.preset("flexible").items()])
    art = save_model(tmp_path / "v1.safetensors", random_model(cfg), ModelHeader.from_config(cfg, version="v1")).read_bytes()
    bus = InMemoryBus()
    bus.queryable("model/get", lambda q: ModelReply(ok=True, version=q.version, artifact=art))
    forecasts: list[GripForecast] = []
    bus.subscribe("grip/forecast", forecasts.append)
    nf = len(grip.FEATURES)
    slips = grip.GripClassifier(
        horizon_T=cfg.model.horizon_T,
        slide_mm=1,
        turn_deg=15,
        mean=[0.0] * nf,
        std=[1.0] * nf,
        weights=[0.0] * nf,
        bias=4.0,
        train_windows=10,
        train_held=0.0,
    )
    stop = threading.Event()
    close = node.start(bus, cfg, stop)
    try:
        bus.query("optimizer/control", OptimizerControl(algorithm="stabilizer", model_version="v1", grip_classifier=slips))
        wait_for(lambda: _status(bus).model_version == "v1", 10, "v1 in use")
        _commands_for_trial(bus, keep_id=1)
        wait_for(lambda: len(forecasts) == 3, 10, "a forecast per step")
        assert all(f.holds is False and f.p_slip == pytest.approx(1 / (1 + np.exp(-4.0))) for f in forecasts)
        assert all(len(f.features) == len(grip.ALL_FEATURES) for f in forecasts)
        forecasts.clear()
        bus.query("optimizer/control", OptimizerControl(algorithm="anticipatory"))  # another controller: the model's own (none)
        _commands_for_trial(bus, keep_id=2)
        wait_for(lambda: len(forecasts) == 3, 10, "a forecast per step")
        assert all(f.p_slip is None for f in forecasts)
    finally:
        close()
        bus.close()


def test_stats_go_out_every_stats_every_steps_and_the_prediction_error_still_spans_the_skipped_steps(served):
    """A box serving many hands sends a hand's figures every n-th step: the commands still answer
    every step, and the model's error at a reported step is scored over the T steps before it,
    the unreported ones included (the tracker keeps them; it skips only the forward pass)."""
    cfg, files = served
    cfg = build_config(cfg.model_dump(mode="json"), ["optimizer.stats_every_steps=5"])
    bus = InMemoryBus()
    bus.queryable("model/get", lambda q: ModelReply(ok=True, version="v1", artifact=files["v1"]))
    stop = threading.Event()
    close = node.start(bus, cfg, stop)
    try:
        bus.publish("model/announce", ModelAnnouncement(version="v1", data_id="d", test_loss=0.1))
        wait_for(lambda: _status(bus).model_version == "v1", 10, "model v1 in use")
        stats = []
        bus.subscribe("optimizer/stats", stats.append)
        T = cfg.model.horizon_T
        got = _commands_for_trial(bus, keep_id=1, n=2 * T + 2)  # steps 100 .. 100 + 2T + 1, one at a time
        assert [c.step for c in got] == list(range(100, 100 + 2 * T + 2))
        wait_for(lambda: any(s.step == 120 for s in stats), 10, "the stats of step 120")
        assert sorted(s.step for s in stats) == [100, 105, 110, 115, 120]
        by_step = {s.step: s for s in stats}
        # T + 1 states of the trial are there from step 100 + T on: scored there, never before
        assert by_step[100].pred_error_1 is None and by_step[105].pred_error_1 is None
        assert by_step[110].pred_error_1 is not None and by_step[120].pred_error_T is not None
    finally:
        close()
        bus.close()


@pytest.mark.parametrize("gather_ms", [0.0, 1000.0])
def test_serving_hands_that_tick_apart_gather_steps_them_in_one_batch(served, gather_ms):
    """Hands tick at their own phases. Stepped as they come (gather_ms 0) each state is its own
    tick; with a gather window the worker waits for the other hand's state and steps both in one
    batched search, and optimizer/status accounts for the ticks, the hand-steps and their time."""
    cfg, files = served
    home = InMemoryBus("grasp/h0/")
    home.queryable("model/get", lambda q: ModelReply(ok=True, version="v1", artifact=files["v1"]))
    # h2 is served but never speaks: a silent hand is not waited for
    multi = build_config(cfg.model_dump(mode="json"), ['optimizer.hands=["h0", "h1", "h2"]', f"optimizer.gather_ms={gather_ms}"])
    stop = threading.Event()
    close = node.start(home, multi, stop)
    views = {h: home.view(h) for h in ("h0", "h1", "h2")}
    try:
        home.declare_alive("trainer")
        for v in views.values():
            wait_for(lambda v=v: _status(v).model_version == "v1", 10, "model in use")
        got: list[str] = []
        for h, v in views.items():
            v.subscribe("hand/command", lambda c, h=h: got.append(h))
        before = _status(home)  # (the silent h2 has never sent a state)
        s = [0.5] * 13
        st = HandState(step=5, hand_time_s=1.0, s=s, i=[9.0] * 8, u_applied=[0.0] * 4, mode="stabilize", s_keep=s, keep_id=1)
        views["h0"].publish("hand/state", st)
        if gather_ms == 0:
            wait_for(lambda: got == ["h0"], 10, "h0 answered at once")
        else:
            assert not got  # waiting for h1's state (1 s at most)
        t1 = time.perf_counter()
        views["h1"].publish("hand/state", st)
        wait_for(lambda: len(got) == 2, 10, "both answered")
        assert time.perf_counter() - t1 < 0.8  # not the window's end: h2, silent, is not waited for
        after = _status(home)
        ticks, steps = after.ticks - before.ticks, after.batch_steps - before.batch_steps
        assert (ticks, steps) == ((2, 2) if gather_ms == 0 else (1, 2))
        assert after.search_s > before.search_s
    finally:
        close()
        home.close()
