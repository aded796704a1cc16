"""hand-IO's gate: arbitration, validation, clamping, rate limiting, watchdog, s_keep capture."""

import numpy as np
import pytest

from grasp_stabilizer.services.hand_io.core import DriverMismatch, HandIOCore, check_info, check_reading
from grasp_stabilizer.shared.contracts.config import build_config
from grasp_stabilizer.shared.contracts.msgs import Command, ControlRequest, DriverInfo
from grasp_stabilizer.shared.contracts.sensing import RawSensors
from grasp_stabilizer.shared.contracts.wire import to_msg

L0 = [0.12, 0.12, 0.056, 0.013]


def _info(**kw):
    base = dict(
        driver="sim",
        min_length_m=[0.08, 0.08, 0.02, 0.002],
        max_length_m=[0.22, 0.22, 0.12, 0.06],
        max_tension_n=[120.0] * 4,
        n_loadcells=9,
        rate_hz=5.0,
        clock="lockstep",
        grasp_posture_m=L0,
        step=0,
    )
    return DriverInfo(**{**base, **kw})


def _raw(t=0.0, c=1.0):
    return RawSensors(np.array(L0), np.zeros(4), np.full(4, 45.0), np.full(9, c), t)


@pytest.fixture
def core():
    c = HandIOCore(build_config(), _info())
    c.on_reading(_raw(), 0)
    return c


def _activate(core, controller="optimizer"):
    assert core.control(ControlRequest(op="set_mode", mode="stabilize", controller=controller)).ok


def test_state_is_in_model_units(core):
    st = core.on_reading(_raw(c=20.0), 1)
    assert st.step == 1 and st.mode == "hold"
    assert st.s[:4] == pytest.approx([45.0 / 200] * 4) and st.s[4:] == pytest.approx([2.0] * 9)
    assert st.i[:4] == pytest.approx([x * 100 for x in L0])


def test_hold_mode_refuses_every_command(core):
    v = core.on_command(Command(step=0, controller="optimizer", u=[0.1] * 4))
    assert not v.accepted and v.reason == "hold_mode"


def test_only_the_active_controller_is_heard(core):
    _activate(core)
    assert core.on_command(Command(step=0, controller="search_collector", u=[0.1] * 4)).reason == "not_active"
    assert core.on_command(Command(step=0, controller="optimizer", u=[0.1] * 4)).accepted
    assert core.counters["refused:not_active"] == 1


def test_commands_must_name_the_current_or_previous_step(core):
    _activate(core)
    for k in range(1, 5):
        core.on_reading(_raw(), k)
    assert core.on_command(Command(step=2, controller="optimizer", u=[0.0] * 4)).reason == "old_step"
    assert core.on_command(Command(step=5, controller="optimizer", u=[0.0] * 4)).reason == "future_step"
    assert core.on_command(Command(step=3, controller="optimizer", u=[0.0] * 4)).accepted  # one late step is fine
    assert core.on_command(Command(step=4, controller="optimizer", u=[0.0] * 4)).accepted
    assert core.on_command(Command(step=4, controller="optimizer", u=[0.0] * 3)).reason == "shape"


def test_commands_are_clamped_and_rate_limited(core):
    _activate(core)
    cfg = core.cfg
    core.on_command(Command(step=0, controller="optimizer", u=[-9.0, 9.0, 0.2, 0.0]))
    target, _ = core.advance()
    du = cfg.hand_io.max_du_per_step
    # clamped to [u_min, u_max] = [-0.5, 2.0], then at most max_du_per_step from u = 0
    assert core.u_cur.tolist() == pytest.approx([-du, du, 0.2, 0.0])
    assert core.counters["clamped"] == 1 and core.counters["rate_limited"] == 1
    assert target == pytest.approx(np.array(L0) + core.u_cur / 100.0)
    for k in range(1, 10):
        core.on_reading(_raw(), k)
        core.on_command(Command(step=k, controller="optimizer", u=[-9.0, 9.0, 0.2, 0.0]))
        core.advance()
    assert core.u_cur.tolist() == pytest.approx([cfg.limits.u_min, cfg.limits.u_max, 0.2, 0.0])


def test_targets_never_leave_the_driver_limits():
    c = HandIOCore(build_config(overrides=["hand_io.max_du_per_step=5"]), _info(max_length_m=[0.125, 0.22, 0.12, 0.06]))
    c.on_reading(_raw(), 0)
    _activate(c)
    c.on_command(Command(step=0, controller="optimizer", u=[2.0, 0.0, 0.0, 0.0]))
    target, _ = c.advance()
    assert target[0] == pytest.approx(0.125)


def test_watchdog_holds_the_last_safe_command_when_the_controller_goes_quiet(core):
    _activate(core)
    core.on_command(Command(step=0, controller="optimizer", u=[-0.3] * 4))
    core.advance()
    events = []
    for k in range(1, 8):
        core.on_reading(_raw(), k)
        _, ev = core.advance()  # nothing came
        events.append(ev)
        assert core.u_cur.tolist() == pytest.approx([-0.3] * 4)
    n = core.cfg.hand_io.watchdog_periods
    assert events.index("watchdog") == n - 1 and events.count("watchdog") == 1
    assert core.counters["missed"] == 7
    # a valid command ends the watchdog
    core.on_command(Command(step=7, controller="optimizer", u=[-0.2] * 4))
    core.advance()
    assert not core.watchdog_active


def test_capture_keep_averages_the_next_readings(core):
    core.control(ControlRequest(op="capture_keep", keep_s=1.0))  # 5 steps at 5 Hz
    assert core.capturing
    for k, c in enumerate([1.0, 2.0, 3.0, 4.0, 5.0], start=1):
        st = core.on_reading(_raw(c=c * 10), k)
    assert not core.capturing and st.keep_id == 1
    assert st.s_keep[4:] == pytest.approx([3.0] * 9)


def test_a_driver_with_other_dims_is_refused():
    with pytest.raises(ValueError, match="muscles"):
        HandIOCore(build_config(), _info(grasp_posture_m=[0.1, 0.1]))


@pytest.mark.parametrize(
    "field, value, says",
    [
        ("n_loadcells", 5, "DriverInfo.n_loadcells: the driver declares 5 load cells, the configured hand has 9"),
        ("rate_hz", 10.0, "DriverInfo.rate_hz: the driver runs at 10 Hz, the configured control rate is 5 Hz"),
        ("max_length_m", [0.22, 0.22, 0.12], "DriverInfo.max_length_m: the driver declares 3 muscles"),
        ("grasp_posture_m", [0.30, 0.12, 0.056, 0.013], "DriverInfo.grasp_posture_m"),
        ("min_length_m", [0.3, 0.08, 0.02, 0.002], "DriverInfo.min_length_m/max_length_m"),
        ("max_tension_n", [120.0, 0.0, 120.0, 120.0], "DriverInfo.max_tension_n"),
        ("channel_names", ["a", "b", "c"], "DriverInfo.channel_names: 3 names for 4 channels"),
        ("loadcell_names", ["tip"], "DriverInfo.loadcell_names: 1 names for 9 load cells"),
    ],
)
def test_a_driver_that_does_not_fit_is_refused_naming_the_field(field, value, says):
    with pytest.raises(DriverMismatch) as err:
        check_info(build_config(), _info(**{field: value}))
    assert says in str(err.value)
    check_info(build_config(), _info())  # the fitting one passes


def test_a_driver_info_of_an_older_bridge_without_names_still_decodes_and_fits():
    """DriverInfo/1 gained channel_names and loadcell_names; a bridge written before sends neither
    (the payload below is what it sends) and is still accepted."""
    import msgpack

    from grasp_stabilizer.shared.contracts.codec import decode, encode

    old = _info().model_dump(mode="python")
    del old["channel_names"], old["loadcell_names"]
    info = decode(msgpack.packb({"schema": "grasp.DriverInfo/1", "data": old}, use_bin_type=True), DriverInfo)
    assert info.channel_names == [] and info.loadcell_names == []
    check_info(build_config(), info)
    named = _info(channel_names=["m1", "m2", "m3", "m4"], loadcell_names=[f"c{k}" for k in range(9)])
    assert decode(encode(named), DriverInfo).channel_names == ["m1", "m2", "m3", "m4"]
    check_info(build_config(), named)


def test_readings_of_the_wrong_shape_are_refused_by_reason():
    cfg = build_config()
    good = to_msg(_raw(), 3, 0)
    assert check_reading(cfg, good) is None
    assert check_reading(cfg, good.model_copy(update={"loadcell_n": [1.0] * 5})) == "shape"
    assert check_reading(cfg, good.model_copy(update={"muscle_tension_n": [1.0] * 3})) == "shape"
    # a non-finite value never passes the decoder; the gate refuses it all the same
    assert (
        check_reading(cfg, good.model_construct(**{**good.__dict__, "muscle_tension_n": [1.0, float("nan"), 1.0, 1.0]}))
        == "non_finite"
    )


def test_hand_io_imports_no_heavy_dependency():
    import subprocess
    import sys

    code = (
        "import sys; import grasp_stabilizer.services.hand_io.node, grasp_stabilizer.services.hand_io.core, grasp_stabilizer.services.hand_io.link, grasp_stabilizer.shared.runtime.bus, grasp_stabilizer.shared.runtime.service, "
        "grasp_stabilizer.shared.hand.bridge, grasp_stabilizer.shared.contracts.wire, grasp_stabilizer.shared.runtime.acl; "
        "heavy = [m for m in ('torch', 'mujoco', 'rerun', 'pyarrow') if m in sys.modules]; print(heavy); sys.exit(1 if heavy else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_a_state_that_went_out_under_another_controller_is_awaited_from_no_one(core):
    """A switch of controller within a mode (stabilize under "a", then under "b"): "b" never saw
    that state under it, so no command is due for it - no lockstep wait, and no miss counted."""
    _activate(core, "a")
    core.on_reading(_raw(), 1)
    assert core.awaits_command(1)
    _activate(core, "b")
    assert not core.awaits_command(1)
    core.advance(1)
    assert core.counters.get("missed", 0) == 0
    core.on_reading(_raw(), 2)
    assert core.awaits_command(2)  # from the next state on, "b" is in charge
