"""The MuJoCo hand simulation: the physics behind the simulated driver. No zenoh, no rerun.

One :class:`HandSim` owns one ``MjModel``/``MjData``. It steps the physics for one control period
per :meth:`HandSim.step`, scripting the arm (the mocap body the wrist is compliantly welded to)
and, for the broom, the other hand. Nothing in it injects force, slip or release: whatever happens
to the grip comes from contacts, friction and the tendons.

Readings are SI (:class:`grasp_stabilizer.shared.sensing.RawSensors`): tendon length (m), length velocity (m/s),
tension (N, pulling positive) and nine touch sensors (N), the touch sensors averaged over the
control period (they chatter at impacts), all with seeded Gaussian noise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from grasp_stabilizer.shared.sensing import RawSensors
from grasp_stabilizer.services.sim_hand import tasks
from grasp_stabilizer.services.sim_hand.scene import GRIP_POINT_HAND, Scene, TaskName, ToolParams, build_scene, tool_params

N_MUSCLES = 4
N_LOADCELLS = 9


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
    timing_jitter: float = 0.05  # relative jitter of each motion cycle's period
    amplitude_jitter: float = 0.15  # relative jitter of each cycle's amplitude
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
    """The hand, a tool and a task; ``step(target_length_m)`` advances one control period."""

    def __init__(self, task: TaskName = "hammer", tool: ToolParams | None = None, seed: int = 0, params: SimParams | None = None):
        import mujoco

        self.mj = mujoco
        self.task = task
        self.task_spec = tasks.get(task)  # the task's motion and release rule
        self.tool = tool or tool_params(task)
        self.params = params or SimParams()
        self.scene: Scene = build_scene(task, self.tool)
        self.m = self.scene.model
        self.d = mujoco.MjData(self.m)
        self.rng = np.random.default_rng(seed)
        self.seed = seed
        m = self.m
        name = lambda t, n: mujoco.mj_name2id(m, t, n)  # noqa: E731
        OBJ = mujoco.mjtObj
        self._sid = {
            k: m.sensor_adr[name(OBJ.mjOBJ_SENSOR, k)]
            for k in ["l_m1", "l_m2", "l_m3", "l_m4", "ldot_m1", "ldot_m2", "ldot_m3", "ldot_m4", "F_m1", "F_m2", "F_m3", "F_m4"]
        }
        self._l_adr = np.array([self._sid[f"l_m{k}"] for k in range(1, 5)])
        self._v_adr = np.array([self._sid[f"ldot_m{k}"] for k in range(1, 5)])
        self._f_adr = np.array([self._sid[f"F_m{k}"] for k in range(1, 5)])
        cells = ["C_index", "C_middle", "C_ring", "C_little", "C_thumb", "C_palm0", "C_palm1", "C_palm2", "C_palm3"]
        c_adr = np.array([m.sensor_adr[name(OBJ.mjOBJ_SENSOR, c)] for c in cells])
        assert np.all(np.diff(c_adr) == 1), "hand.xml must declare the nine touch sensors consecutively"
        self._c_slice = slice(int(c_adr[0]), int(c_adr[-1]) + 1)
        self._eq_place = name(OBJ.mjOBJ_EQUALITY, "placement")
        self._tool_body = name(OBJ.mjOBJ_BODY, "tool")
        self._hand_body = name(OBJ.mjOBJ_BODY, "hand")
        self._arm_mocap = m.body_mocapid[name(OBJ.mjOBJ_BODY, "arm")]
        other = name(OBJ.mjOBJ_BODY, "other_hand")
        self._other_mocap = m.body_mocapid[other] if other >= 0 else -1
        self.ctrl_min_m = m.actuator_ctrlrange[:, 0].copy()
        self.ctrl_max_m = m.actuator_ctrlrange[:, 1].copy()
        self.max_tension_n = -m.actuator_forcerange[:, 0].copy()
        self.period_s = 1.0 / self.params.rate_hz
        self.n_sub = max(1, round(self.period_s / m.opt.timestep))
        self.l_target_0_m = np.zeros(N_MUSCLES)
        self.step_index = 0
        self.task_started_at_s: float | None = None
        self._cycle_start = 0.0
        self._cycle_period = self.tool.period_s / self.tool.speed
        self._cycle_amp = self.tool.amplitude_m
        self._arm_home = self.scene.hand_pos.copy()
        self._other_home = self.d.mocap_pos[self._other_mocap].copy() if self._other_mocap >= 0 else None
        self._rel0: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
        self._lost_since: float | None = None
        self.released_at_s: float | None = None
        W = mujoco.mjtWarning
        self._bad_warnings = [W.mjWARN_BADQPOS, W.mjWARN_BADQVEL, W.mjWARN_BADQACC]
        self._bad_counts = [0, 0, 0]
        self._targets = self._read_lengths()
        self.d.ctrl[:] = self._targets
        mujoco.mj_forward(m, self.d)

    # --- the driver-facing surface ----------------------------------------------------------
    @property
    def time_s(self) -> float:
        return float(self.d.time)

    def check_targets(self, target_length_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """Validate actuator targets; raise :class:`TargetError` naming what is wrong."""
        t = np.asarray(target_length_m, dtype=np.float64)
        if t.shape != (N_MUSCLES,):
            raise TargetError(f"expected {N_MUSCLES} target lengths, got shape {t.shape}")
        if not np.all(np.isfinite(t)):
            raise TargetError(f"target lengths must be finite, got {t.tolist()}")
        bad = np.flatnonzero((t < self.ctrl_min_m) | (t > self.ctrl_max_m))
        if len(bad):
            k = int(bad[0])
            raise TargetError(
                f"target length of muscle {k + 1} = {t[k]:.4f} m is outside its range "
                f"[{self.ctrl_min_m[k]:.3f}, {self.ctrl_max_m[k]:.3f}] m"
            )
        return t

    def step(self, target_length_m: NDArray[np.float64]) -> RawSensors:
        """Hold ``target_length_m`` for one control period; the period's readings."""
        self.d.ctrl[:] = self._targets = self.check_targets(target_length_m)
        m, d, step = self.m, self.d, self.mj.mj_step
        acc_c = np.zeros(N_LOADCELLS)
        cells = self._c_slice
        arm, other = self._motion_for_period()
        mocap = d.mocap_pos
        for k in range(self.n_sub):
            if arm is not None:
                mocap[self._arm_mocap] = arm[k]
                if other is not None:
                    mocap[self._other_mocap] = other[k]
            step(m, d)
            acc_c += d.sensordata[cells]
        self.step_index += 1
        self._check_diverged()
        raw = self._reading(acc_c / self.n_sub)
        self._detect_release(raw)
        return raw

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

    def _read_lengths(self) -> NDArray[np.float64]:
        self.mj.mj_forward(self.m, self.d)
        return self.d.sensordata[self._l_adr].copy()

    def _reading(self, loadcell_n: NDArray[np.float64]) -> RawSensors:
        p, r, sd = self.params, self.rng, self.d.sensordata
        return RawSensors(
            muscle_length_m=sd[self._l_adr] + r.normal(0, p.noise_length_m, N_MUSCLES),
            muscle_velocity_m_s=sd[self._v_adr] + r.normal(0, p.noise_velocity_m_s, N_MUSCLES),
            muscle_tension_n=-sd[self._f_adr] + r.normal(0, p.noise_tension_n, N_MUSCLES),
            loadcell_n=np.maximum(0.0, loadcell_n + r.normal(0, p.noise_loadcell_n, N_LOADCELLS)),
            hand_time_s=float(self.d.time),
        )

    # --- scripted motion -------------------------------------------------------------------
    def _motion_for_period(self) -> tuple[NDArray[np.float64] | None, NDArray[np.float64] | None]:
        """Mocap positions of the arm (and the other hand) for each physics step of this period.

        Computed once per control period, vectorised: the physics loop only copies rows.
        A motion cycle lasts at least 0.1 s / speed; each new cycle draws seeded jitter of its
        period and amplitude.
        """
        if self.task_started_at_s is None:
            return None, None
        dt = self.m.opt.timestep
        times = self.d.time + dt * np.arange(self.n_sub)
        phase = np.empty(self.n_sub)
        amp = np.empty(self.n_sub)
        p = self.params
        for k, t in enumerate(times):  # cheap scalar bookkeeping; the geometry below is vectorised
            if t - self._cycle_start >= self._cycle_period:
                self._cycle_start += self._cycle_period
                self._cycle_period = self.tool.period_s / self.tool.speed * (1 + p.timing_jitter * self.rng.uniform(-1, 1))
                self._cycle_amp = self.tool.amplitude_m * (1 + p.amplitude_jitter * self.rng.uniform(-1, 1))
            phase[k] = 2 * np.pi * (t - self._cycle_start) / self._cycle_period
            # the motion fades in over its first cycle: no jump of the arm at the start
            ramp = min(1.0, (t - self.task_started_at_s) / (self.tool.period_s / self.tool.speed))
            amp[k] = self._cycle_amp * ramp
        arm = np.tile(self._arm_home, (self.n_sub, 1))
        other = None
        if self._other_mocap >= 0 and self._other_home is not None:
            other = np.tile(self._other_home, (self.n_sub, 1))
        self.task_spec.motion(arm, other, amp, phase)
        return arm, other

    # --- procedures -------------------------------------------------------------------------
    def grasp(self) -> RawSensors:
        """Close on the placed tool until each muscle pulls ``grasp_tension_n``; that posture is
        ``l_target_0``. Then switch the placement weld off and let the tool settle."""
        m, d = self.m, self.d
        d.eq_active[self._eq_place] = 1
        F_grasp = self.tool.grasp_tension_n
        targets = self._read_lengths()
        done = np.zeros(N_MUSCLES, dtype=bool)
        rate = 0.05 * m.opt.timestep  # 5 cm/s of target motion: slow enough to be quasi-static
        for _ in range(int(4.0 / m.opt.timestep)):
            tension = -d.sensordata[self._f_adr]
            # a muscle is closed when it pulls F_grasp, or when its target reaches the range's end
            done |= (tension >= F_grasp) | (targets - rate < self.ctrl_min_m)
            targets = np.where(done, targets, targets - rate)
            d.ctrl[:] = targets
            self.mj.mj_step(m, d)
            if done.all():
                break
        self.l_target_0_m = targets.copy()
        d.ctrl[:] = targets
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
        return float((2 * np.pi * (float(self.d.time) - self._cycle_start) / self._cycle_period) % (2 * np.pi))

    def start_task(self) -> None:
        """Begin the task's scripted motion from now."""
        self.task_started_at_s = self._cycle_start = float(self.d.time)

    # --- ground truth -----------------------------------------------------------------------
    def _relative_pose(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        d = self.d
        Rh = d.xmat[self._hand_body].reshape(3, 3)
        Rt = d.xmat[self._tool_body].reshape(3, 3)
        p = Rh.T @ (d.xpos[self._tool_body] - d.xpos[self._hand_body])
        return p, Rh.T @ Rt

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
        s_proj = float(np.clip(np.dot(GRIP_POINT_HAND - p, axis_now), lo, hi))
        distance = float(np.linalg.norm(GRIP_POINT_HAND - (p + s_proj * axis_now)))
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
