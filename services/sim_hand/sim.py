"""The MuJoCo hand simulation: the physics behind the simulated driver. No zenoh, no rerun.

One :class:`HandSim` owns one ``MjModel``/``MjData``. It steps the physics for one control period
per :meth:`HandSim.step`, scripting the arm (the mocap body the wrist is compliantly welded to)
and, for the broom, the other hand. Nothing in it injects force, slip or release: whatever happens
to the grip comes from contacts, friction and the tendons.

The hand is a plug-in (:mod:`grasp_stabilizer.services.sim_hand.hands`): the project's hand by
default, or another (MyoHand). Readings are SI (:class:`grasp_stabilizer.shared.contracts.sensing.RawSensors`),
per channel: length (m), length velocity (m/s), tension (N, pulling positive), and the hand's touch
sensors (N), the touch sensors averaged over the control period (they chatter at impacts), all with
seeded Gaussian noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from grasp_stabilizer.services.sim_hand import tasks
from grasp_stabilizer.services.sim_hand.plan_errors import PlanErrors
from grasp_stabilizer.services.sim_hand.scene import HandName, Scene, TaskName, ToolParams, build_scene, tool_params
from grasp_stabilizer.shared.contracts.sensing import RawSensors


class SimulationDiverged(RuntimeError):
    """The physics produced non-finite state; the message names the step."""


class TargetError(ValueError):
    """Actuator targets that are malformed, non-finite or outside the muscle range."""


@dataclass(frozen=True)
class SimParams:
    """Simulation settings beyond the tool: timing, noise, release detection."""

    rate_hz: float = 5.0
    noise_length_m: float = 2e-5
    noise_velocity_m_s: float = 2e-4
    noise_tension_n: float = 0.3
    noise_loadcell_n: float = 0.15
    record_load: bool = False  # record the tool's load on the hand and the summed tension within each period (ground truth)
    load_every: int = (
        5  # ... every this many physics steps (12.5 ms at the hand's 2.5 ms step; reading the contacts costs ~50 us)
    )
    bout_jitter: float = 0.2  # relative jitter of each bout's work and rest time (the tool gives their means)
    release_force_n: float = 0.3  # all load cells below this ...
    release_hold_s: float = 0.5  # ... for this long, or
    release_distance_m: float = 0.05  # the handle this far from the grip point: released
    settle_s: float = 1.5  # after the placement weld is switched off


@dataclass
class ToolPose:
    """Ground truth the real robot never had: the tool in the palm frame since the grasp settled."""

    slide_mm: float  # along the handle axis
    rot_deg: float  # total rotation angle
    distance_m: float  # from the grip point to the nearest point of the handle's axis segment


class HandSim:
    """The hand, a tool and a task; ``step(target_length_m)`` advances one control period.

    ``hand``: a registered hand (default: the project's); ``hand_settings``: its ``hands.<name>``
    config section (None: its defaults)."""

    def __init__(
        self,
        task: TaskName = "hammer",
        tool: ToolParams | None = None,
        seed: int = 0,
        params: SimParams | None = None,
        hand: HandName | None = None,
        hand_settings: dict | None = None,
    ):
        import mujoco

        from grasp_stabilizer.services.sim_hand import hands

        self.mj = mujoco
        self.task = task
        self.task_spec = tasks.get(task)  # the task's motion and release rule
        self.tool = tool or tool_params(task)
        self.params = params or SimParams()
        self.hand = hands.get(hand or hands.default())
        self.hand_settings = self.hand.settings({self.hand.name: hand_settings or {}})
        self.scene: Scene = build_scene(task, self.tool, self.hand.name, self.hand_settings)
        self.m = self.scene.model
        self.d = mujoco.MjData(self.m)
        self.rng = np.random.default_rng(seed)
        self.seed = seed
        m = self.m
        name = lambda t, n: mujoco.mj_name2id(m, t, n)  # noqa: E731
        OBJ = mujoco.mjtObj
        self.io = self.hand.bind(m, self.hand_settings)  # the hand's channels and load cells
        self.n_channels = len(self.io.channels)
        self.n_loadcells = len(self.io.loadcells)
        self._c_slice = self.io.loadcell_slice
        self._eq_place = name(OBJ.mjOBJ_EQUALITY, "placement")
        self._tool_body = name(OBJ.mjOBJ_BODY, "tool")
        self._hand_body = name(OBJ.mjOBJ_BODY, "hand")
        # +1 / -1 for a contact pair (geom1, geom2) of the hand on the tool / the tool on the hand
        on_tool = m.geom_bodyid == self._tool_body
        on_hand = m.body_rootid[m.geom_bodyid] == self._hand_body
        self._pair_sign = np.zeros((m.ngeom, m.ngeom))
        self._pair_sign[np.ix_(on_hand, on_tool)] = 1.0
        self._pair_sign[np.ix_(on_tool, on_hand)] = -1.0
        self._first3 = np.arange(3)
        self.load_n = np.zeros(0)  # the last period's load samples (record_load), N
        self.pose_samples = np.zeros((0, 3))  # ... and the tool's (t s, slide mm, turn deg) at the same instants
        self._substeps = 0  # physics steps since the start (where the load samples fall)
        self.truth_tension_n = np.zeros(0)  # ... and summed muscle tension, N (no sensor noise)
        self._arm_mocap = m.body_mocapid[name(OBJ.mjOBJ_BODY, "arm")]
        other = name(OBJ.mjOBJ_BODY, "other_hand")
        self._other_mocap = m.body_mocapid[other] if other >= 0 else -1
        self.ctrl_min_m = self.io.ctrl_min_m.copy()
        self.ctrl_max_m = self.io.ctrl_max_m.copy()
        self.max_tension_n = self.io.max_tension_n.copy()
        self.period_s = 1.0 / self.params.rate_hz
        self.n_sub = max(1, round(self.period_s / m.opt.timestep))
        self.l_target_0_m = np.zeros(self.n_channels)
        self.step_index = 0
        self.task_started_at_s: float | None = None
        # the motion's own seeded streams: the sensor noise (self.rng) never depends on them
        self._motion_rng = np.random.default_rng([seed, 1])
        self._bout_rng = np.random.default_rng([seed, 2])
        # the arm's plan errors (off by default), drawn from their own stream: the motion's draws are
        # the same with them or without
        self.plan_errors = PlanErrors.of(self.tool, np.random.default_rng([seed, 3]), self._nominal_cycle_s)
        self._cycles: list[tuple[float, float, float]] = []  # (start s, period s, amplitude m), the current first
        self._bouts: list[tuple[float, float]] = []  # work windows (start s, end s)
        self._arm_home = self.scene.hand_pos.copy()
        # the arm's stroke scale: each stroke's amplitude x this when it is drawn (the tool's
        # arm_scale: a uniformly slowed arm; an arm that listens to the grip forecast sets it per stroke)
        self.stroke_scale = float(self.tool.arm_scale)
        self.arm_path_m = 0.0  # the arm's (wrist's) path since the task started, m: the task's work
        self._arm_last: NDArray[np.float64] | None = None
        self._other_home = self.d.mocap_pos[self._other_mocap].copy() if self._other_mocap >= 0 else None
        self._rel0: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
        self._lost_since: float | None = None
        self.released_at_s: float | None = None
        W = mujoco.mjtWarning
        self._bad_warnings = [W.mjWARN_BADQPOS, W.mjWARN_BADQVEL, W.mjWARN_BADQACC]
        self._bad_counts = [0, 0, 0]
        self._targets = self._read_lengths()
        self.io.apply(self.d, self._targets)
        mujoco.mj_forward(m, self.d)

    # --- the driver-facing surface ----------------------------------------------------------
    @property
    def time_s(self) -> float:
        return float(self.d.time)

    def check_targets(self, target_length_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """Validate actuator targets; raise :class:`TargetError` naming what is wrong."""
        t = np.asarray(target_length_m, dtype=np.float64)
        if t.shape != (self.n_channels,):
            raise TargetError(f"expected {self.n_channels} target lengths, got shape {t.shape}")
        if not np.all(np.isfinite(t)):
            raise TargetError(f"target lengths must be finite, got {t.tolist()}")
        bad = np.flatnonzero((t < self.ctrl_min_m) | (t > self.ctrl_max_m))
        if len(bad):
            k = int(bad[0])
            raise TargetError(
                f"target length of {self._channel_name(k)} = {t[k]:.4f} m is outside its range "
                f"[{self.ctrl_min_m[k]:.3f}, {self.ctrl_max_m[k]:.3f}] m"
            )
        return t

    def step(self, target_length_m: NDArray[np.float64]) -> RawSensors:
        """Hold ``target_length_m`` for one control period; the period's readings."""
        targets = self._targets = self.check_targets(target_length_m)
        m, d, step = self.m, self.d, self.mj.mj_step
        apply = self.io.apply
        servo = apply if self.io.servo_each_step else None
        if servo is None:
            apply(d, targets)
        acc_c = np.zeros(self.n_loadcells)
        cells = self._c_slice
        arm, other = self._motion_for_period()
        if arm is not None:
            self._add_path(arm)
        mocap = d.mocap_pos
        every = self.params.load_every if self.params.record_load else 0
        loads, tensions = [], []
        poses: list[tuple[float, float]] = []
        for k in range(self.n_sub):
            if arm is not None:
                mocap[self._arm_mocap] = arm[k]
                if other is not None:
                    mocap[self._other_mocap] = other[k]
            if servo is not None:
                servo(d, targets)
            step(m, d)
            acc_c += d.sensordata[cells]
            self._substeps += 1
            # every ``every``-th physics step of the trial (not of the period: evenly spaced whatever the period)
            if every and self._substeps % every == 0:
                f = self.hand_force_on_tool_n()
                loads.append(math.sqrt(float(f.dot(f))))  # = np.linalg.norm(f), without its checks
                tensions.append(float(np.sum(self.io.tension_n(d))))
                if self._rel0 is not None:
                    poses.append((float(d.time), *self._slide_turn()))
        if every:
            self.load_n, self.truth_tension_n = np.array(loads), np.array(tensions)
            self.pose_samples = np.array(poses) if poses else np.zeros((0, 3))
        self.step_index += 1
        self._check_diverged()
        raw = self._reading(acc_c / self.n_sub)
        self._detect_release(raw)
        return raw

    def hand_force_on_tool_n(self) -> NDArray[np.float64]:
        """The net force the hand's contacts exert on the tool now, world frame, N: the tool's
        load on the hand. The squeeze's opposing normal forces cancel in the sum; what remains
        carries the tool's weight, its inertia and the impacts it takes (at rest in the air: m g
        upwards)."""
        d = self.d
        n = d.ncon
        if n == 0:
            return np.zeros(3)
        c = d.contact
        g = c.geom[:n]
        sign = self._pair_sign[g[:, 0], g[:, 1]]
        (k,) = sign.nonzero()
        if not len(k):
            return np.zeros(3)
        # elliptic cones: a contact's first three constraint forces are its normal and two tangential
        # forces in the contact frame (whose rows are the normal, from geom1 to geom2, and the tangents)
        f = d.efc_force[c.efc_address[k][:, None] + self._first3]
        return np.einsum("n,ni,nij->j", sign[k], f, c.frame[k].reshape(-1, 3, 3))

    def _check_diverged(self) -> None:
        """Raise :class:`SimulationDiverged` if the physics went non-finite this period.

        MuJoCo answers a NaN/Inf/huge state by resetting mjData and counting a warning, which would
        let a run go on silently from the initial pose; its counters are checked here, with qpos.
        """
        d = self.d
        counts = [int(d.warning[w].number) for w in self._bad_warnings]
        if counts != self._bad_counts or not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
            self._bad_counts = counts
            raise SimulationDiverged(
                f"simulation diverged (non-finite or huge state, MuJoCo warnings {counts}) at control step "
                f"{self.step_index}, t = {d.time:.3f} s"
            )

    def _channel_name(self, k: int) -> str:
        return f"muscle {k + 1}" if self.io.channels[k] == f"m{k + 1}" else f"channel {k + 1} ({self.io.channels[k]})"

    def _read_lengths(self) -> NDArray[np.float64]:
        self.mj.mj_forward(self.m, self.d)
        return np.array(self.io.length_m(self.d), dtype=np.float64)

    def _reading(self, loadcell_n: NDArray[np.float64]) -> RawSensors:
        p, r, d, io = self.params, self.rng, self.d, self.io
        n, n_c = self.n_channels, self.n_loadcells
        return RawSensors(
            muscle_length_m=io.length_m(d) + r.normal(0, p.noise_length_m, n),
            muscle_velocity_m_s=io.velocity_m_s(d) + r.normal(0, p.noise_velocity_m_s, n),
            muscle_tension_n=io.tension_n(d) + r.normal(0, p.noise_tension_n, n),
            loadcell_n=np.maximum(0.0, loadcell_n + r.normal(0, p.noise_loadcell_n, n_c)),
            hand_time_s=float(self.d.time),
        )

    # --- scripted motion -------------------------------------------------------------------
    # Each motion cycle has its own period and amplitude, drawn with seeded jitter from a stream of
    # its own (not the sensor noise's) one cycle before it starts, so that the arm's plan
    # (:meth:`plan`) can carry it. Work may come in bouts: a seeded schedule of motion and rest.
    def _nominal_cycle_s(self) -> float:
        return self.tool.period_s / self.tool.speed

    def _draw_cycle(self, start_s: float) -> tuple[float, float, float]:
        """The cycle that starts at ``start_s``: (start, period, amplitude), jittered."""
        tl, r = self.tool, self._motion_rng
        period = self._nominal_cycle_s() * (1 + tl.tempo_jitter * r.uniform(-1, 1))
        amp = tl.amplitude_m * (1 + tl.amplitude_jitter * r.uniform(-1, 1))
        return (start_s, period, amp * self.stroke_scale)

    def _advance_cycles(self, until_s: float) -> None:
        """Forget the cycles that ended before the period now starting, and know every cycle that
        begins before ``until_s`` plus the one after it (drawn one cycle ahead)."""
        cy = self._cycles
        now = float(self.d.time)
        while len(cy) > 1 and cy[1][0] <= now:
            cy.pop(0)
        while cy[-1][0] <= until_s:
            last = cy[-1]
            cy.append(self._draw_cycle(last[0] + last[1]))

    def _bout_windows(self, until_s: float) -> list[tuple[float, float]]:
        """The work windows (start, end) of the bout schedule up to ``until_s``, each work and rest
        time drawn +-bout_jitter around the tool's from the bouts' own seeded stream."""
        tl, bw, p = self.tool, self._bouts, self.params
        while not bw or bw[-1][1] <= until_s:
            if bw:
                start = bw[-1][1] + tl.bout_rest_s * (1 + p.bout_jitter * self._bout_rng.uniform(-1, 1))
            else:
                assert self.task_started_at_s is not None
                start = self.task_started_at_s
            bw.append((start, start + tl.bout_work_s * (1 + p.bout_jitter * self._bout_rng.uniform(-1, 1))))
        return bw

    def envelope(self, times: NDArray[np.float64]) -> NDArray[np.float64]:
        """How much of each cycle's amplitude the arm moves with at ``times`` (0..1): the motion
        fades in over one nominal cycle from the task's start (no jump of the arm), and in bouts
        fades in and out over one cycle at each bout's ends and stands still at rest."""
        t0 = self.task_started_at_s
        env = np.zeros(len(times))
        if t0 is None:
            return env
        ramp = self._nominal_cycle_s()
        if not self.tool.in_bouts:
            return np.clip((times - t0) / ramp, 0.0, 1.0)
        for a, b in self._bout_windows(float(times[-1])):
            inside = (times >= a) & (times < b)
            env[inside] = np.minimum(1.0, np.minimum((times[inside] - a) / ramp, (b - times[inside]) / ramp))
        return np.clip(env, 0.0, 1.0)

    def _phase_amp(
        self, times: NDArray[np.float64], envelope_at: float | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Phase (rad) and amplitude (m) of the motion at ``times``; read only. Past the cycles
        known so far the nominal cycle is assumed (what a plan that far ahead can know).
        ``envelope_at``: the bouts' envelope as it is at that instant throughout (a plan that does
        not announce a bout's start or stop)."""
        cy = self._cycles
        starts = np.array([c[0] for c in cy])
        periods = np.array([c[1] for c in cy])
        amps = np.array([c[2] for c in cy])
        end_known = starts[-1] + periods[-1]
        k = np.clip(np.searchsorted(starts, times, side="right") - 1, 0, len(cy) - 1)
        phase = 2 * np.pi * (times - starts[k]) / periods[k]
        amp = amps[k].copy()
        beyond = times >= end_known
        if np.any(beyond):
            nominal = self._nominal_cycle_s()
            phase[beyond] = 2 * np.pi * ((times[beyond] - end_known) / nominal % 1.0)
            amp[beyond] = self.tool.amplitude_m * self.stroke_scale
        env = self.envelope(times) if envelope_at is None else self.envelope(np.array([envelope_at]))[0]
        return phase, amp * env

    def _arm_positions(
        self,
        times: NDArray[np.float64],
        envelope_at: float | None = None,
        amp_scale: NDArray[np.float64] | None = None,
        phase_amp: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
        """``phase_amp``: :meth:`_phase_amp` at ``times`` when the caller has it already."""
        phase, amp = self._phase_amp(times, envelope_at) if phase_amp is None else phase_amp
        if amp_scale is not None:
            amp = amp * amp_scale
        arm = np.tile(self._arm_home, (len(times), 1))
        other = None
        if self._other_mocap >= 0 and self._other_home is not None:
            other = np.tile(self._other_home, (len(times), 1))
        self.task_spec.motion(arm, other, amp, phase)
        return arm, other

    def _motion_for_period(self) -> tuple[NDArray[np.float64] | None, NDArray[np.float64] | None]:
        """Mocap positions of the arm (and the other hand) for each physics step of this period.

        Computed once per control period, vectorised: the physics loop only copies rows.
        """
        if self.task_started_at_s is None:
            return None, None
        times = self.d.time + self.m.opt.timestep * np.arange(self.n_sub)
        self._advance_cycles(float(times[-1]))
        return self._arm_positions(times)

    def _add_path(self, arm: NDArray[np.float64]) -> None:
        last = self._arm_home if self._arm_last is None else self._arm_last
        self.arm_path_m += float(np.sum(np.linalg.norm(np.diff(np.vstack([last, arm]), axis=0), axis=1)))
        self._arm_last = arm[-1].copy()

    def draws_next_period(self) -> bool:
        """Whether the next control period draws a stroke (a cycle starts in it, and the one after it
        is drawn then): where an arm that listens takes in the latest forecast. Read only."""
        if self.task_started_at_s is None or not self._cycles:
            return False
        end = float(self.d.time) + self.m.opt.timestep * (self.n_sub - 1)
        return self._cycles[-1][0] <= end

    #: the features of the arm's plan, per control period (see :meth:`plan`)
    PLAN_FEATURES = ("amplitude_m", "offset_m")

    def plan(self, steps: int, periods_per_row: int = 1) -> NDArray[np.float64]:
        """The arm's planned motion over the next ``steps`` control periods, ``(steps, 2)``: per
        period the mean planned stroke amplitude (m; 0 at rest, faded at a bout's ends) and the
        mean distance of the planned wrist position from its rest pose (m: where in the stroke the
        arm will be). From the trajectory the task will command - its schedule, and each cycle's
        jitter as far as it is drawn, the nominal cycle beyond - so only what the robot knows in
        advance, nothing of the tool. Zero before the task starts.

        (Why not the planned acceleration: the scripted arm jumps where one cycle's amplitude
        meets the next's, and a finite-difference acceleration there is a spike of ~100 m/s^2
        that swamps the rest; position and amplitude carry the same timing without it.)

        ``periods_per_row``: each row covers that many of the simulation's periods (the sensors
        faster than the control rate: a row per control period)."""
        out = np.zeros((steps, len(self.PLAN_FEATURES)))
        if self.task_started_at_s is None:
            return out
        per = self.n_sub * max(1, int(periods_per_row))
        times = self.d.time + self.m.opt.timestep * np.arange(steps * per)
        self._advance_cycles(float(self.d.time))
        # what the arm announces: its motion, or - with plan errors - the motion off by a stroke's
        # timing and amplitude error, its bouts' starts and stops left out (the motion is unchanged)
        errs = self.plan_errors
        at, scale, env_at = (
            (times, None, None) if errs is None else errs.announced(times, float(self.d.time), self.task_started_at_s)
        )
        phase, amp = self._phase_amp(at, env_at)
        arm, _ = self._arm_positions(at, env_at, scale, (phase, amp.copy()))  # a task's motion() may work in place
        if scale is not None:
            amp = amp * scale
        out[:, 0] = amp.reshape(steps, per).mean(axis=1)
        out[:, 1] = np.linalg.norm(arm - self._arm_home, axis=1).reshape(steps, per).mean(axis=1)
        return out

    # --- procedures -------------------------------------------------------------------------
    def grasp(self) -> RawSensors:
        """Close on the placed tool until each channel pulls ``grasp_tension_n`` (for the hand's
        ``grasp_hold_s``); that posture is ``l_target_0``. Then switch the placement weld off and
        let the tool settle."""
        m, d, hand, io = self.m, self.d, self.hand, self.io
        hand.before_grasp(m, d, self.hand_settings)
        d.eq_active[self._eq_place] = 1
        F_grasp = self.tool.grasp_tension_n
        targets = self._read_lengths()
        done = np.zeros(self.n_channels, dtype=bool)
        held = np.zeros(self.n_channels, dtype=int)
        hold_steps = max(1, round(hand.grasp_hold_s / m.opt.timestep))
        rate = hand.grasp_rate_m_s * m.opt.timestep  # slow enough to be quasi-static
        for _ in range(int(4.0 / m.opt.timestep)):
            tension = io.tension_n(d)
            # a channel is closed when it pulls F_grasp (long enough), or its target reaches the range's end
            held = np.where(tension >= F_grasp, held + 1, 0)
            done |= (held >= hold_steps) | (targets - rate < self.ctrl_min_m)
            targets = np.where(done, targets, targets - rate)
            io.apply(d, targets)
            self.mj.mj_step(m, d)
            if done.all():
                break
        self.l_target_0_m = targets.copy()
        io.apply(d, targets)
        d.eq_active[self._eq_place] = 0
        raw = None
        for _ in range(max(1, round(self.params.settle_s / self.period_s))):
            raw = self.step(self.l_target_0_m)
        assert raw is not None
        self._rel0 = self._relative_pose()
        self._lost_since = None
        self.released_at_s = None
        return raw

    @property
    def phase_rad(self) -> float | None:
        """Where the task's motion is in its cycle now, radians in [0, 2 pi) (the hammer's stroke
        top is 0, its strike pi); None before the task starts. Read only: no random draw."""
        if self.task_started_at_s is None:
            return None
        phase, _ = self._phase_amp(np.array([float(self.d.time)]))
        return float(phase[0] % (2 * np.pi))

    def start_task(self) -> None:
        """Begin the task's scripted motion from now: the first cycle is the nominal one, the next
        is drawn (one cycle ahead), and so is the bout schedule's first bout."""
        t0 = self.task_started_at_s = float(self.d.time)
        self._cycles = [(t0, self._nominal_cycle_s(), self.tool.amplitude_m * self.stroke_scale)]
        self._bouts = []
        self._advance_cycles(t0)

    # --- ground truth -----------------------------------------------------------------------
    def _relative_pose(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        d = self.d
        Rh = d.xmat[self._hand_body].reshape(3, 3)
        Rt = d.xmat[self._tool_body].reshape(3, 3)
        p = Rh.T @ (d.xpos[self._tool_body] - d.xpos[self._hand_body])
        return p, Rh.T @ Rt

    def _slide_turn(self) -> tuple[float, float]:
        """:meth:`tool_pose`'s slide (mm) and turn (deg) alone, the same arithmetic: what the truth
        record samples every few physics steps, without the grip distance it does not need."""
        p, R = self._relative_pose()
        p0, R0 = self._rel0 if self._rel0 is not None else (p, R)
        slide = float(np.dot(p - p0, R0 @ self.scene.handle_axis_tool))
        dR = R @ R0.T
        cos = (float(dR[0, 0] + dR[1, 1] + dR[2, 2]) - 1) / 2  # = (np.trace(dR) - 1) / 2
        clipped = cos if cos != cos else min(1.0, max(-1.0, cos))  # np.clip's: a NaN (a diverged state) stays NaN
        return slide * 1e3, float(np.degrees(np.arccos(clipped)))

    def tool_pose(self) -> ToolPose:
        """The tool's pose in the palm frame relative to where it settled after the grasp."""
        p, R = self._relative_pose()
        p0, R0 = self._rel0 if self._rel0 is not None else (p, R)
        axis_hand = R0 @ self.scene.handle_axis_tool
        slide = float(np.dot(p - p0, axis_hand))
        dR = R @ R0.T
        angle = float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1.0, 1.0))))
        # the handle segment in the hand frame; the tool has left the hand when the grip point is
        # far from it (off the axis, or past an end), not when it merely slid along it
        axis_now = R @ self.scene.handle_axis_tool
        lo, hi = self.scene.handle_span_m
        grip = self.scene.grip_point_hand
        s_proj = float(np.clip(np.dot(grip - p, axis_now), lo, hi))
        distance = float(np.linalg.norm(grip - (p + s_proj * axis_now)))
        return ToolPose(slide_mm=slide * 1e3, rot_deg=angle, distance_m=distance)

    def _detect_release(self, raw: RawSensors) -> None:
        """Released: all load cells near zero, or the handle out of the fist, for release_hold_s.

        Both must persist: a stick that swings out for an instant and falls back is still held.
        The time reported is when the condition began, relative to the task's start.
        """
        if self.released_at_s is not None or self._rel0 is None:
            return
        p = self.params
        t = raw.hand_time_s
        lost = self.task_spec.released(self, raw)
        if not lost:
            self._lost_since = None
            return
        self._lost_since = t if self._lost_since is None else self._lost_since
        if t - self._lost_since >= p.release_hold_s - 1e-9:
            self.released_at_s = self._lost_since - (self.task_started_at_s or 0.0)

    @property
    def released(self) -> bool:
        return self.released_at_s is not None
