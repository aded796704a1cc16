"""An example hardware bridge: a tendon hand behind a (fake) serial line, served with the bridge kit.

Your hand's bridge is this file with ``FakeSerialDevice`` replaced by your port (pyserial,
python-can, a vendor SDK): one driver class, and ``run_bridge`` serves it on the bus.

    python examples/fake_serial_bridge.py --set control.rate_hz=5 \
        --set 'bus.mode="client"' --set 'bus.connect=["tcp/127.0.0.1:7447"]'

The fake device speaks a line protocol many servo controllers resemble: ``I`` -> limits,
``T l1 l2 l3 l4`` -> set target lengths (m), ``R`` -> one status line (lengths, velocities,
tensions, load cells). Inside it, each muscle follows its target with a lag; a shorter muscle
pulls harder, and the load cells feel the pull.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from grasp_stabilizer.shared.contracts.sensing import RawSensors
from grasp_stabilizer.shared.hand.bridge import run_bridge
from grasp_stabilizer.shared.hand.driver import DriverLimits

N_MUSCLES, N_CELLS = 4, 9
MIN_M, MAX_M, GRASP_M = 0.100, 0.140, 0.120  # per muscle: shortest, longest, grasp posture (u = 0)
MAX_TENSION_N = 80.0


class FakeSerialDevice:
    """Stands in for the hand's controller board at the other end of the serial line."""

    def __init__(self, seed: int = 0, tau_s: float = 0.15):
        self.rng = np.random.default_rng(seed)
        self.tau_s = tau_s
        self.length = np.full(N_MUSCLES, GRASP_M)
        self.target = self.length.copy()
        self.velocity = np.zeros(N_MUSCLES)
        self.mix = self.rng.uniform(0.2, 1.0, (N_CELLS, N_MUSCLES))  # how each load cell feels each tendon
        self.t_last = time.monotonic()

    def transact(self, line: str) -> str:
        op, *args = line.split()
        now = time.monotonic()
        dt, self.t_last = now - self.t_last, now
        old = self.length.copy()
        self.length += (self.target - self.length) * (1 - np.exp(-dt / self.tau_s))
        self.velocity = (self.length - old) / max(dt, 1e-6)
        if op == "I":
            return f"{MIN_M} {MAX_M} {GRASP_M} {MAX_TENSION_N} {N_CELLS}"
        if op == "T":
            self.target = np.clip(np.array([float(a) for a in args]), MIN_M, MAX_M)
            return "OK"
        if op == "R":
            tension = np.clip(20.0 + 1500.0 * (GRASP_M + 0.005 - self.length), 0.0, MAX_TENSION_N)
            cells = self.mix @ tension / N_MUSCLES + self.rng.normal(0, 0.05, N_CELLS)
            return " ".join(f"{v:.6g}" for v in [*self.length, *self.velocity, *tension, *np.maximum(cells, 0.0)])
        return "ERR unknown op"


class SerialTendonHand:
    """The driver (:class:`grasp_stabilizer.shared.hand.driver.HandDriver`): what the bridge kit serves on the bus."""

    name = "fake-serial"

    def __init__(self, rate_hz: float = 5.0, port: FakeSerialDevice | None = None):
        self.rate_hz = rate_hz
        self.port = port or FakeSerialDevice()
        self._limits: DriverLimits | None = None
        self._next_t = 0.0
        self._t0 = time.monotonic()

    def connect(self) -> DriverLimits:
        if self._limits is None:
            lo, hi, _, fmax, cells = self.port.transact("I").split()
            n = np.ones(N_MUSCLES)
            self._limits = DriverLimits(n * float(lo), n * float(hi), n * float(fmax), int(cells), self.rate_hz)
            self._next_t = time.monotonic()
        return self._limits

    def limits(self) -> DriverLimits:
        return self.connect()

    def grasp_posture_m(self) -> np.ndarray:
        return np.full(N_MUSCLES, GRASP_M)

    def read(self, timeout_s: float | None = None) -> RawSensors:
        # the hand's clock: one reading per control period, on the period's boundary
        self._next_t += 1.0 / self.rate_hz
        time.sleep(max(0.0, self._next_t - time.monotonic()))
        v = np.array([float(x) for x in self.port.transact("R").split()])
        n = N_MUSCLES
        return RawSensors(v[:n], v[n : 2 * n], v[2 * n : 3 * n], v[3 * n :], time.monotonic() - self._t0)

    def write(self, target_length_m: np.ndarray) -> np.ndarray:
        lim = self.connect()
        t = np.asarray(target_length_m, dtype=np.float64)
        if t.shape != (N_MUSCLES,) or not np.all(np.isfinite(t)) or np.any(t < lim.min_length_m) or np.any(t > lim.max_length_m):
            raise ValueError(f"targets {t} outside the hand's limits")  # hand-IO never sends these; refuse anyway
        if self.port.transact("T " + " ".join(f"{x:.6f}" for x in t)) != "OK":
            raise IOError("the hand did not acknowledge the targets")
        return t

    def close(self) -> None:
        pass


def main(argv: list[str] | None = None) -> None:
    from grasp_stabilizer.shared.runtime.service import parse_config

    args = sys.argv[1:] if argv is None else argv
    rate = parse_config(args, "fake serial bridge").control.rate_hz  # the bridge runs at the configured rate
    run_bridge(lambda: SerialTendonHand(rate_hz=rate), args, name="bridge", description="A fake serial tendon hand")


if __name__ == "__main__":
    main()
