"""A small synthetic plant with the hand's dimensions: the stand-in for tests and quick pipelines.

Not the MuJoCo hand: a lumped, quasi-physical model, cheap enough to run thousands of control
steps in a unit test, but honest - nothing in it is scripted to degrade. Per muscle group j:

* finger closure ``x_j`` (tendon excursion, m); muscle length ``l_j = l_rest - x_j``;
* pull-only position servo on length: tension ``F_j = kp * max(0, l_j - l_target_j)``, capped;
* finger spring ``k_s * x_j`` and, once the finger touches the tool handle at gap ``g_j``, a
  contact force ``N_j = k_c * (x_j - g_j)``; closure relaxes to the force balance with time
  constant ``tau``;
* the handle is tapered: the tool's slide ``sigma`` along it (and its roll ``theta``) open or close
  the gaps, so a tool that slips loses contact;
* the tool is held by friction: it slides only while the load along the handle (gravity plus the
  task's impacts) exceeds ``mu`` times the grip's normal force, at a rate set by a slip damping.

So hammering loosens the grasp through the physics (slip -> larger gaps -> weaker grip -> more
slip), and a firmer command (shorter target lengths) both restores contact and raises friction:
the controller has something to work with. Load cells: five fingertips (index and middle share
muscle 1 by a pulley, ring and little muscle 2, the thumb muscles 3 and 4) and four palm zones,
averaged over the control period, with seeded Gaussian noise. Readings are SI
(:class:`grasp_stabilizer.shared.contracts.sensing.RawSensors`); the plant never sees model units.

Other sizes (``n_muscles``, ``n_loadcells``: a hand of another shape, for the tests that every size
comes from the hand): the per-muscle constants repeat in order, each muscle drives two finger
cells by a pulley as muscle 1 does, the rest are palm zones (at least one), and the grip's friction
is scaled to the same total as four muscles give.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from grasp_stabilizer.shared.contracts.sensing import RawSensors
from grasp_stabilizer.shared.hand.driver import DriverLimits

N_MUSCLES = 4
N_LOADCELLS = 9


@dataclass(frozen=True)
class SyntheticHandParams:
    """Physical constants of the synthetic plant (SI)."""

    l_rest_m: float = 0.10  # muscle length with the finger fully open
    kp_n_per_m: float = 8000.0  # servo stiffness on length
    f_max_n: float = 200.0  # tension limit
    k_spring_n_per_m: float = 2000.0  # finger spring (the machined springs)
    k_contact_n_per_m: float = 6000.0  # finger pad + handle compliance
    tau_s: float = 0.08  # closure time constant
    gap0_m: tuple[float, ...] = (0.008, 0.008, 0.007, 0.009)  # handle surface at the grasp
    taper_per_m: tuple[float, ...] = (0.10, 0.14, 0.06, 0.04)  # gap opening per metre of slide
    roll_m_per_rad: tuple[float, ...] = (0.004, -0.004, 0.003, -0.003)
    closure0_m: float = 0.0133  # feedforward closure l_rest - l_target_0 (the tool's grasp posture)
    mu: float = 0.9  # friction of pads on the handle
    slip_damping_n_s_per_m: float = 4000.0
    roll_damping_nm_s_per_rad: float = 4.0
    roll_grip_m: float = 0.012  # lever of the grip against roll (handle radius)
    tool_mass_kg: float = 0.35
    gravity_m_s2: float = 9.81
    gravity_axial_fraction: float = 0.3  # share of the tool's weight along the handle (arm pose)
    slide_stop_m: float = 0.025  # the hammer head meets the hand: a hard stop
    # loadcell noise, tension noise, length noise (1 sigma)
    noise_loadcell_n: float = 0.2
    noise_tension_n: float = 0.5
    noise_length_m: float = 2e-5
    substep_s: float = 0.005


@dataclass(frozen=True)
class HammerTask:
    """Periodic impacts along the handle (a hammer hitting a plate), with seeded jitter."""

    period_s: float = 1.0
    impact_n: float = 140.0  # peak load along the handle during a hit
    impact_duration_s: float = 0.02
    roll_torque_nm: float = 0.6  # peak roll torque during a hit
    jitter: float = 0.15  # relative jitter of period and amplitude


class SyntheticHand:
    """The synthetic plant; ``step(target_length_m)`` advances one control period."""

    def __init__(
        self,
        params: SyntheticHandParams | None = None,
        task: HammerTask | None = None,
        rate_hz: float = 5.0,
        seed: int = 0,
        n_muscles: int = N_MUSCLES,
        n_loadcells: int = N_LOADCELLS,
    ):
        if n_muscles < 1 or n_loadcells < 2:
            raise ValueError(f"the synthetic hand needs >= 1 muscle and >= 2 load cells, got {n_muscles} and {n_loadcells}")
        self.n, self.n_cells = n_muscles, n_loadcells
        self.p = params or SyntheticHandParams()
        self.task = task
        self.period_s = 1.0 / rate_hz
        self.rng = np.random.default_rng(seed)
        n = n_muscles
        self.l_target_0_m = np.full(n, self.p.l_rest_m - self.p.closure0_m)
        self._gap0 = np.resize(np.asarray(self.p.gap0_m), n)
        self._taper = np.resize(np.asarray(self.p.taper_per_m), n)
        self._roll = np.resize(np.asarray(self.p.roll_m_per_rad), n)
        self._grip_scale = N_MUSCLES / n  # the same grip of all muscles together as four give
        self.x = np.zeros(n)  # closure starts open
        self.x_dot = np.zeros(n)
        self.sigma_m = 0.0
        self.theta_rad = 0.0
        self.time_s = 0.0
        self.tasks_active = False
        self._next_hit_s = 0.0
        self._hit_amp = 1.0

    # --- physics -------------------------------------------------------------------------------
    def _gaps(self) -> NDArray[np.float64]:
        return self._gap0 + self._taper * self.sigma_m + self._roll * self.theta_rad

    def _forces(self, x: NDArray[np.float64], l_target: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        p = self.p
        tension = np.clip(p.kp_n_per_m * ((p.l_rest_m - x) - l_target), 0.0, p.f_max_n)
        normal = p.k_contact_n_per_m * np.maximum(0.0, x - self._gaps())
        return tension, normal

    def _equilibrium(self, l_target: NDArray[np.float64]) -> NDArray[np.float64]:
        """Closure where tension balances spring and contact (piecewise linear, solved exactly)."""
        p = self.p
        e = p.l_rest_m - l_target  # closure the servo asks for
        kp, ks, kc = p.kp_n_per_m, p.k_spring_n_per_m, p.k_contact_n_per_m
        g = self._gaps()
        free = kp * e / (kp + ks)
        touch = (kp * e + kc * g) / (kp + ks + kc)
        x = np.where(free > g, touch, free)
        return np.maximum(0.0, x)

    def _impact_load(self, t: float) -> tuple[float, float]:
        task = self.task
        if task is None or not self.tasks_active:
            return 0.0, 0.0
        if t >= self._next_hit_s + task.impact_duration_s:
            self._next_hit_s += task.period_s * (1.0 + task.jitter * self.rng.uniform(-1, 1))
            self._hit_amp = 1.0 + task.jitter * self.rng.uniform(-1, 1)
        if self._next_hit_s <= t < self._next_hit_s + task.impact_duration_s:
            # half-sine pulse
            ph = (t - self._next_hit_s) / task.impact_duration_s
            a = self._hit_amp * np.sin(np.pi * ph)
            return task.impact_n * a, task.roll_torque_nm * a
        return 0.0, 0.0

    def step(self, target_length_m: NDArray[np.float64]) -> RawSensors:
        """Hold ``target_length_m`` for one control period; return the period's readings."""
        l_target = np.asarray(target_length_m, dtype=np.float64)
        if l_target.shape != (self.n,) or not np.all(np.isfinite(l_target)):
            raise ValueError(f"target_length_m must be {self.n} finite values, got {target_length_m!r}")
        p = self.p
        n_sub = max(1, round(self.period_s / p.substep_s))
        dt = self.period_s / n_sub
        decay = np.exp(-dt / p.tau_s)
        acc_tension = np.zeros(self.n)
        acc_load = np.zeros(self.n_cells)
        x_start = self.x.copy()
        for _ in range(n_sub):
            x_eq = self._equilibrium(l_target)
            self.x = x_eq + (self.x - x_eq) * decay
            tension, normal = self._forces(self.x, l_target)
            grip_n = float(normal.sum())
            if self.n != N_MUSCLES:
                grip_n *= self._grip_scale
            load_n, torque_nm = self._impact_load(self.time_s)
            load_n += p.tool_mass_kg * p.gravity_m_s2 * p.gravity_axial_fraction
            cap = p.mu * 2.0 * grip_n  # fingers and palm both hold the handle
            excess = abs(load_n) - cap
            if excess > 0:
                self.sigma_m += np.sign(load_n) * excess / p.slip_damping_n_s_per_m * dt
            cap_r = p.mu * 2.0 * grip_n * p.roll_grip_m
            excess_r = abs(torque_nm) - cap_r
            if excess_r > 0:
                self.theta_rad += np.sign(torque_nm) * excess_r / p.roll_damping_nm_s_per_rad * dt
            self.sigma_m = min(self.sigma_m, p.slide_stop_m)
            acc_tension += tension
            acc_load += self._loadcells(normal, load_n)
            self.time_s += dt
        self.x_dot = (self.x - x_start) / self.period_s
        r = self.rng
        return RawSensors(
            muscle_length_m=(p.l_rest_m - self.x) + r.normal(0, p.noise_length_m, self.n),
            muscle_velocity_m_s=-self.x_dot + r.normal(0, p.noise_length_m / self.period_s * 0.1, self.n),
            muscle_tension_n=acc_tension / n_sub + r.normal(0, p.noise_tension_n, self.n),
            loadcell_n=np.maximum(0.0, acc_load / n_sub + r.normal(0, p.noise_loadcell_n, self.n_cells)),
            hand_time_s=self.time_s,
        )

    def _loadcells(self, normal: NDArray[np.float64], axial_n: float) -> NDArray[np.float64]:
        """Fingertip and palm forces from the group normal forces and the tool's pose."""
        th = np.tanh(self.theta_rad * 4.0)  # roll shifts load between paired fingers
        if (self.n, self.n_cells) != (N_MUSCLES, N_LOADCELLS):
            return self._loadcells_any(normal, axial_n, th)
        tips = np.array(
            [
                normal[0] * (0.5 + 0.3 * th),  # index  (pulley branch of muscle 1)
                normal[0] * (0.5 - 0.3 * th),  # middle
                normal[1] * (0.5 + 0.3 * th),  # ring   (pulley branch of muscle 2)
                normal[1] * (0.5 - 0.3 * th),  # little
                normal[2] + 0.5 * normal[3],  # thumb
            ]
        )
        # the palm presses back with the grip; the contact centre moves with the slide
        palm_total = normal.sum()
        centres = np.array([-0.015, -0.005, 0.005, 0.015])
        w = np.exp(-(((centres - 0.5 * self.sigma_m) / 0.012) ** 2))
        w /= w.sum()
        palm = palm_total * w * 0.5 + 0.02 * abs(axial_n) * w
        return np.concatenate([tips, palm])

    def _loadcells_any(self, normal: NDArray[np.float64], axial_n: float, th: float) -> NDArray[np.float64]:
        """Another size: each muscle's two pulley branches are finger cells (in order, as many as
        fit), the rest palm zones; the palm as above."""
        n_palm = max(1, self.n_cells - 2 * self.n)
        k = np.arange(self.n_cells - n_palm)
        tips = normal[(k // 2) % self.n] * np.where(k % 2 == 0, 0.5 + 0.3 * th, 0.5 - 0.3 * th)
        centres = np.linspace(-0.015, 0.015, n_palm)
        w = np.exp(-(((centres - 0.5 * self.sigma_m) / 0.012) ** 2))
        w /= w.sum()
        palm = normal.sum() * self._grip_scale * w * 0.5 + 0.02 * abs(axial_n) * w
        return np.concatenate([tips, palm])

    # --- procedures ----------------------------------------------------------------------------
    def grasp(self, settle_steps: int = 15) -> RawSensors:
        """Close to the tool's feedforward posture ``l_target_0`` and let the tool settle."""
        raw = None
        for _ in range(settle_steps):
            raw = self.step(self.l_target_0_m)
        assert raw is not None
        return raw

    def start_task(self) -> None:
        """Begin the task's motion (impacts) from now on."""
        self.tasks_active = True
        self._next_hit_s = self.time_s + 0.5 * (self.task.period_s if self.task else 1.0)

    @property
    def tool_slide_mm(self) -> float:
        """Ground truth the real robot never has: slide of the tool along the handle, mm."""
        return self.sigma_m * 1e3

    @property
    def tool_rot_deg(self) -> float:
        """Ground truth: roll of the tool in the hand, degrees."""
        return float(np.degrees(self.theta_rad))


class SyntheticHandDriver:
    """The synthetic plant behind the :class:`grasp_stabilizer.shared.hand.driver.HandDriver` protocol (lockstep only)."""

    def __init__(
        self,
        task: HammerTask | None = None,
        rate_hz: float = 5.0,
        seed: int = 0,
        params: SyntheticHandParams | None = None,
        n_muscles: int = N_MUSCLES,
        n_loadcells: int = N_LOADCELLS,
    ):
        self.hand = SyntheticHand(params, task, rate_hz, seed, n_muscles, n_loadcells)
        self._last: RawSensors | None = None
        self._lo = self.hand.l_target_0_m - 0.02
        self._hi = self.hand.l_target_0_m + 0.03

    def connect(self) -> DriverLimits:
        if self._last is None:
            self._last = self.hand.grasp()
        return self.limits()

    def limits(self) -> DriverLimits:
        h = self.hand
        return DriverLimits(self._lo.copy(), self._hi.copy(), np.full(h.n, h.p.f_max_n), h.n_cells, 1.0 / h.period_s)

    def grasp_posture_m(self) -> NDArray[np.float64]:
        return self.hand.l_target_0_m.copy()

    def read(self, timeout_s: float | None = None) -> RawSensors:
        if self._last is None:
            raise RuntimeError("driver is not connected: call connect() first")
        return self._last

    def write(self, target_length_m: NDArray[np.float64]) -> NDArray[np.float64]:
        t = np.asarray(target_length_m, dtype=np.float64)
        n = self.hand.n
        if t.shape != (n,) or not np.all(np.isfinite(t)) or np.any(t < self._lo) or np.any(t > self._hi):
            raise ValueError(f"target lengths must be {n} finite values within the muscle range, got {t!r}")
        self._last = self.hand.step(t)
        return t.copy()

    def close(self) -> None:
        pass

    def start_task(self) -> None:
        self.hand.start_task()

    @property
    def tool_slide_mm(self) -> float:
        return self.hand.tool_slide_mm

    @property
    def tool_rot_deg(self) -> float:
        return self.hand.tool_rot_deg

    @property
    def released_at_s(self) -> float | None:
        return None  # the synthetic handle has a hard stop: it never leaves the hand
