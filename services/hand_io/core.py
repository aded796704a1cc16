"""hand-IO's pure core: the one gate between controllers and the hand. No zenoh, no torch.

Per control step: a raw reading (SI) becomes a :class:`grasp_stabilizer.shared.contracts.msgs.HandState` in model units; the
active controller's command for that step is validated, clamped to [u_min, u_max], rate-limited
to ``max_du_per_step`` and turned into target lengths inside the driver's limits. If no valid
command comes for ``watchdog_periods`` steps while a controller is active, the watchdog holds the
last safe command (the last one applied) and reports it. Every refusal is counted by reason.

The reflex (``hand_io.reflex``; docs/design.md): a command may carry the load-cell force the model
expects (``reflex_ref_n``). At every reading until the next command - with the sensors faster than
the control rate, several per step - a shortfall below it squeezes every channel by
``gain x shortfall`` (the gain clamped to the gate's own limit), growing at most ``max_step_mm`` a
reading, to at most ``max_mm``, letting go at ``decay_per_s``; the squeezed command is clamped to
[u_min, u_max] as every command. It acts only in ``stabilize`` under a live controller: a switch of
mode keeps the squeeze as the held command; when the watchdog holds, the reflex takes no new squeeze
and lets go of the one there at ``decay_per_s`` (the last safe command is the controller's last,
without it). The most the targets move in a control step is then ``max_du_per_step`` from the
command plus ``max_mm`` from the reflex.

Arbitration: mode ``hold`` accepts no commands (the hand holds what it has); ``search`` and
``stabilize`` accept commands only from the named controller.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from grasp_stabilizer.shared.contracts import units
from grasp_stabilizer.shared.contracts.config import Config
from grasp_stabilizer.shared.contracts.msgs import (
    Command,
    ControlReply,
    ControlRequest,
    DriverInfo,
    HandState,
    Mode,
    RawSensorsMsg,
)
from grasp_stabilizer.shared.contracts.sensing import RawSensors, contact_state, control_state, target_length_m
from grasp_stabilizer.shared.model.evaluation import keep_steps, s_keep_of


class DriverMismatch(ValueError):
    """A driver whose ``DriverInfo`` does not fit the configured hand; the message names the field."""


def check_info(cfg: Config, info: DriverInfo) -> None:
    """Refuse a driver that does not fit the configured hand, naming the first field that does not.

    The model was trained on the configured sizes and control rate; a driver with other sizes
    would feed it misshapen states, and one at another rate would make its predictions wrong.
    """
    n = cfg.hand.n_muscles
    n_cells = cfg.hand.n_loadcells
    for name in ("min_length_m", "max_length_m", "max_tension_n", "grasp_posture_m"):
        if len(getattr(info, name)) != n:
            raise DriverMismatch(
                f"DriverInfo.{name}: the driver declares {len(getattr(info, name))} muscles, "
                f"the configured hand has {n} (hand.n_muscles)"
            )
    if info.n_loadcells != n_cells:
        raise DriverMismatch(
            f"DriverInfo.n_loadcells: the driver declares {info.n_loadcells} load cells, the configured "
            f"hand has {n_cells} (hand.n_loadcells)"
        )
    # names are optional (older bridges send none); given, there is one per channel and load cell
    if info.channel_names and len(info.channel_names) != n:
        raise DriverMismatch(f"DriverInfo.channel_names: {len(info.channel_names)} names for {n} channels (hand.n_muscles)")
    if info.loadcell_names and len(info.loadcell_names) != n_cells:
        raise DriverMismatch(
            f"DriverInfo.loadcell_names: {len(info.loadcell_names)} names for {n_cells} load cells (hand.n_loadcells)"
        )
    want_hz = cfg.control.sensor_hz
    if abs(info.rate_hz - want_hz) > 1e-6 * want_hz:
        what = (
            f"the configured control rate is {want_hz:g} Hz (control.rate_hz; the model predicts steps of that period)"
            if not cfg.control.sensor_rate_hz
            else f"the configured sensors' rate is {want_hz:g} Hz (control.sensor_rate_hz)"
        )
        raise DriverMismatch(f"DriverInfo.rate_hz: the driver runs at {info.rate_hz:g} Hz, {what}")
    lo, hi, l0 = np.array(info.min_length_m), np.array(info.max_length_m), np.array(info.grasp_posture_m)
    if np.any(lo <= 0) or np.any(hi <= lo):
        raise DriverMismatch("DriverInfo.min_length_m/max_length_m: every muscle needs 0 < min_length_m < max_length_m")
    if np.any(l0 < lo) or np.any(l0 > hi):
        raise DriverMismatch("DriverInfo.grasp_posture_m: the grasp posture lies outside [min_length_m, max_length_m]")
    if any(t <= 0 for t in info.max_tension_n):
        raise DriverMismatch("DriverInfo.max_tension_n: every tension limit must be > 0 N")


def check_reading(cfg: Config, msg: RawSensorsMsg) -> str | None:
    """Why a reading cannot become a hand state (``shape``, ``non_finite``), or None if it can."""
    n = cfg.hand.n_muscles
    n_cells = cfg.hand.n_loadcells
    for name, want in (("muscle_length_m", n), ("muscle_velocity_m_s", n), ("muscle_tension_n", n), ("loadcell_n", n_cells)):
        if len(getattr(msg, name)) != want:
            return "shape"
    vals = np.array(msg.muscle_length_m + msg.muscle_velocity_m_s + msg.muscle_tension_n + msg.loadcell_n + [msg.hand_time_s])
    if not np.all(np.isfinite(vals)):  # the decoder refuses these already; a second gate costs nothing
        return "non_finite"
    return None


@dataclass(frozen=True)
class Verdict:
    """What became of a command: accepted (maybe clamped) or refused with a reason."""

    accepted: bool
    reason: str = ""


class HandIOCore:
    """State of the gate: mode, active controller, the command in effect, s_keep, counters."""

    def __init__(self, cfg: Config, info: DriverInfo):
        self.cfg = cfg
        self.n = cfg.hand.n_muscles
        self.counters: Counter[str] = Counter()
        self.mode: Mode = "hold"
        self.controller = ""
        self.keep_id = 0
        self.s_keep: NDArray[np.float64] | None = None
        self._keep_rows: list[NDArray[np.float64]] = []
        self._keep_target = 0
        self.step = -1
        self._mode_at: dict[int, tuple[Mode, str]] = {}
        self.reading = -1  # the last reading's driver step
        rc = cfg.hand_io.reflex
        self.rc = rc
        self._reflex_decay = rc.decay_per_s ** (1.0 / cfg.control.sensor_hz)  # per reading
        self.set_driver(info)

    def set_driver(self, info: DriverInfo) -> None:
        """(Re)bind to a driver: new limits and feedforward posture. The command in effect starts
        from the targets the driver says it holds (``DriverInfo.target_length_m``), so a restart
        of hand-IO, or a link that comes back, goes on from where the hand is rather than jumping
        it back to the grasp posture; a driver that holds none (a new grasp) or does not say
        starts at u = 0, the feedforward grasp.
        Raises :class:`DriverMismatch` (naming the field) for a driver that does not fit."""
        check_info(self.cfg, info)
        self.info = info
        self.l_target_0_m = np.array(info.grasp_posture_m)
        self.min_length_m = np.array(info.min_length_m)
        self.max_length_m = np.array(info.max_length_m)
        self.u_cur = self.held_u(info)
        self._pending: NDArray[np.float64] | None = None
        self._pending_cmd: Command | None = None
        self._quiet = 0  # steps without a valid command while a controller is active
        self.watchdog_active = False
        self.applied_step = -1  # the step whose command is in effect (-1: none since the last switch)
        self.applied_made_s: float | None = None  # ... and when it was made (wall clock)
        self._reset_reflex()

    def _reset_reflex(self) -> None:
        self.reflex_mm = 0.0  # hand_io's reflex squeeze now, on top of u_cur (common to every channel)
        self._reflex_ref_n: float | None = None  # the load-cell force the command in effect expects (None: no reflex)
        self._reflex_gain = 0.0  # mm per N
        self._ctrl_reflex_mm = 0.0  # the controller's own reflex squeeze in the command in effect

    def held_u(self, info: DriverInfo) -> NDArray[np.float64]:
        """The command (model units) that gives the targets ``info`` says the driver holds, inside
        [u_min, u_max]; zeros when it holds none or their number does not fit."""
        held = np.asarray(info.target_length_m, dtype=np.float64)
        if held.shape != (self.n,) or not np.all(np.isfinite(held)):
            return np.zeros(self.n)
        lim = self.cfg.limits
        return np.clip(units.length_m_to_model(held - self.l_target_0_m), lim.u_min, lim.u_max)

    # --- readings ---------------------------------------------------------------------------------
    def on_reading(self, raw: RawSensors, step: int, episode: int = 0) -> HandState:
        """Turn a reading into the state to publish; feeds an s_keep capture in progress."""
        self.step = step
        self._mode_at[step] = (self.mode, self.controller)  # the mode (and controller) the state went out in
        self._mode_at.pop(step - 8, None)
        s, i = contact_state(raw), control_state(raw)
        if len(s) != self.cfg.hand.contact_dim or len(i) != self.cfg.hand.control_dim:
            raise ValueError(
                f"reading has {len(s)} contact and {len(i)} control values; config wants "
                f"{self.cfg.hand.contact_dim} and {self.cfg.hand.control_dim}"
            )
        if self._keep_target:
            self._keep_rows.append(s)
            if len(self._keep_rows) >= self._keep_target:
                self.s_keep = s_keep_of(self._keep_rows)
                self.keep_id += 1
                self._keep_rows, self._keep_target = [], 0
        return HandState(
            step=step,
            hand_time_s=raw.hand_time_s,
            s=s.tolist(),
            i=i.tolist(),
            u_applied=self.u_cur.tolist(),
            mode=self.mode,
            s_keep=None if self.s_keep is None else self.s_keep.tolist(),
            keep_id=self.keep_id,
            episode=episode,
            controller=self.controller,
            lockstep=self.info.clock == "lockstep",
            reading=None if self.reading < 0 or self.reading == step else self.reading,
            reflex_mm=self.reflex_mm,
        )

    # --- commands ---------------------------------------------------------------------------------
    def on_command(self, cmd: Command) -> Verdict:
        """Validate a command for the step just published; the accepted one is applied next."""
        if self.mode == "hold":
            return self._refuse("hold_mode")
        if cmd.controller != self.controller:
            return self._refuse("not_active")
        if cmd.step > self.step:
            return self._refuse("future_step")
        if cmd.step < self.step - 1:
            return self._refuse("old_step")
        if cmd.step <= self.applied_step:
            # that step is answered already (real time applies a command as it arrives): a second
            # command for it, or a late one for the step before, never moves the hand again
            return self._refuse("answered")
        if len(cmd.u) != self.n:
            return self._refuse("shape")
        u = np.asarray(cmd.u, dtype=np.float64)
        if not np.all(np.isfinite(u)):  # messages already refuse NaN; a second gate costs nothing
            return self._refuse("non_finite")
        lim = self.cfg.limits
        clamped = np.clip(u, lim.u_min, lim.u_max)
        if not np.array_equal(clamped, u):
            self.counters["clamped"] += 1
        du = self.cfg.hand_io.max_du_per_step
        limited = np.clip(clamped, self.u_cur - du, self.u_cur + du)
        if not np.array_equal(limited, clamped):
            self.counters["rate_limited"] += 1
        self._pending = limited
        self._pending_cmd = cmd
        self.counters["accepted"] += 1
        return Verdict(True)

    def has_command(self) -> bool:
        """Whether a valid command for the next step is waiting."""
        return self._pending is not None

    def advance(self, due_step: int | None = None) -> tuple[NDArray[np.float64], str | None]:
        """The target lengths (m) to hold from now to the next step, and an event, if any.

        ``due_step`` is the state whose command was due by now: the current step in lockstep, the
        previous one in real time (a command has until the next reading).
        """
        due = self.step if due_step is None else due_step
        event = None
        if self._pending is not None:
            self.apply_pending()
        elif self.applied_step >= due:
            pass  # applied as it arrived (real time): in time
        elif self.awaits_command(due):
            # a miss only if the controller saw this step's state in its mode
            self._quiet += 1
            self.counters["missed"] += 1
            if self._quiet >= self.cfg.hand_io.watchdog_periods and not self.watchdog_active:
                # the controller went quiet: keep the last safe command, say so once
                self.watchdog_active = True
                self.counters["watchdog"] += 1
                # the last safe command is the controller's last: the reflex takes no new reference and
                # lets go of its squeeze at its own rate (decay_per_s), not at once
                self._reflex_ref_n, self._reflex_gain = None, 0.0
                event = "watchdog"
        return self.target(), event

    def apply_pending(self) -> float | None:
        """The accepted command takes effect now (lockstep: at the step; real time: as it arrives,
        since the hand holds the latest target); it arms the reflex with its reference. Returns the
        controller's reflex squeeze (mm) where it rose with this command (for ``hand/reflex``)."""
        cmd = self._pending_cmd
        assert self._pending is not None and cmd is not None
        self.u_cur = self._pending
        self._pending, self._pending_cmd = None, None
        self._quiet = 0
        self.watchdog_active = False
        self.applied_step, self.applied_made_s = cmd.step, cmd.made_s
        rc = self.rc
        if rc.enabled and cmd.reflex_ref_n is not None:
            self._reflex_ref_n = float(cmd.reflex_ref_n)
            self._reflex_gain = min(float(cmd.reflex_gain_mm_per_n), rc.max_gain_mm_per_n)
        else:
            self._reflex_ref_n, self._reflex_gain = None, 0.0
        rose = cmd.reflex_mm > self._ctrl_reflex_mm + 1e-9
        self._ctrl_reflex_mm = cmd.reflex_mm
        return cmd.reflex_mm if rose else None

    def on_sensors(self, loadcell_n: NDArray[np.float64], reading: int) -> float | None:
        """Every reading (the sensors' rate): the reflex compares its load cells (N) with the
        command's reference. Returns the shortfall (N) where the squeeze rose, else None."""
        self.reading = reading
        if self.mode != "stabilize" or self.watchdog_active or self._reflex_ref_n is None:
            self.reflex_mm *= self._reflex_decay  # no new squeeze: what there is lets go
            return None
        rc = self.rc
        shortfall = self._reflex_ref_n - float(np.sum(loadcell_n))
        want = self._reflex_gain * max(0.0, shortfall - rc.deadband_n)
        new = min(rc.max_mm, max(self._reflex_decay * self.reflex_mm, min(want, self.reflex_mm + rc.max_step_mm)))
        rose = new > self.reflex_mm + 1e-9
        self.reflex_mm = new
        return shortfall if rose else None

    def u_effective(self) -> NDArray[np.float64]:
        """The command on the hand: the one in effect with the reflex's squeeze, inside [u_min, u_max]."""
        if self.reflex_mm <= 0.0:
            return self.u_cur
        lim = self.cfg.limits
        return np.clip(self.u_cur - units.length_mm_to_model(self.reflex_mm), lim.u_min, lim.u_max)

    def target(self) -> NDArray[np.float64]:
        """The target lengths (m) for the command on the hand, inside the driver's limits."""
        return np.clip(target_length_m(self.u_effective(), self.l_target_0_m), self.min_length_m, self.max_length_m)

    def awaits_command(self, step: int) -> bool:
        """Whether a command for ``step`` is due from the active controller: only if that state
        went out in its mode and under it (a state that went out just before a switch of mode or
        controller is answered by no one)."""
        return self.mode != "hold" and self._mode_at.get(step) == (self.mode, self.controller)

    def _refuse(self, reason: str) -> Verdict:
        self.counters[f"refused:{reason}"] += 1
        return Verdict(False, reason)

    # --- control ----------------------------------------------------------------------------------
    def control(self, req: ControlRequest) -> ControlReply:
        """``set_mode``, ``capture_keep`` (starts averaging), ``status``."""
        if req.op == "set_mode":
            if req.mode is None:
                return self.reply(False, "set_mode needs a mode")
            if req.mode != "hold" and not req.controller:
                return self.reply(False, f"mode {req.mode} needs a controller")
            self.u_cur = self.u_effective()  # the hand holds what it has: a reflex's squeeze becomes the held command
            self.mode = req.mode
            self.controller = req.controller or ""
            self._pending, self._pending_cmd = None, None
            self._quiet = 0
            self.watchdog_active = False
            self.applied_step = -1
            self._reset_reflex()
        elif req.op == "capture_keep":
            self._keep_rows = []
            self._keep_target = keep_steps(req.keep_s, self.cfg.control.rate_hz)
        return self.reply(True)

    @property
    def capturing(self) -> bool:
        return self._keep_target > 0

    def reply(self, ok: bool, error: str = "") -> ControlReply:
        return ControlReply(
            ok=ok,
            error=error,
            mode=self.mode,
            controller=self.controller,
            step=max(self.step, 0),
            keep_id=self.keep_id,
            s_keep=None if self.s_keep is None else self.s_keep.tolist(),
            reading=self.reading if self.reading >= 0 else None,
            counters=dict(self.counters),
            u_applied=self.u_cur.tolist(),
        )
