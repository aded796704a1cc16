"""A misbehaving hardware bridge, for the fault tests: the example's fake serial hand served by the
bridge kit, told on stdin (one word a line) what to do wrong next:

``shape5`` one reading with 5 load cells; ``nan`` one reading with a NaN tension (sent as raw
msgpack: the message types would refuse it); ``backwards`` one reading whose step is 5 behind;
``restart`` the step counter back to 0 (as a bridge restarted in place); ``info5`` a restart whose
DriverInfo declares 5 load cells; ``fix`` a restart with the right info again.

Every targets message it receives is checked against its limits; ``targets <n> outside <m>`` goes
to stdout on each, so that the test can assert none was outside.
"""

from __future__ import annotations

import math
import sys
import threading
from pathlib import Path

import msgpack

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "examples"))

from fake_serial_bridge import SerialTendonHand  # noqa: E402

from grasp_stabilizer.shared.contracts.msgs import RawSensorsMsg  # noqa: E402
from grasp_stabilizer.shared.contracts.wire import to_msg  # noqa: E402
from grasp_stabilizer.shared.hand.bridge import DriverServer  # noqa: E402
from grasp_stabilizer.shared.runtime.service import parse_config, run_service  # noqa: E402


class FaultyServer(DriverServer):
    def __init__(self, *a, **kw):  # type: ignore[no-untyped-def]
        super().__init__(*a, **kw)
        self.fault = ""
        self.cells = None  # None: the hand's own count; 5: declare (and send) five
        self.targets = 0
        self.outside = 0

    def info(self):  # type: ignore[no-untyped-def]
        info = super().info()
        return info if self.cells is None else info.model_copy(update={"n_loadcells": self.cells})

    def _on_targets(self, msg):  # type: ignore[no-untyped-def]
        lim = self.driver.limits()
        self.targets += 1
        if any(not (lo - 1e-12 <= t <= hi + 1e-12) for t, lo, hi in zip(msg.target_length_m, lim.min_length_m, lim.max_length_m)):
            self.outside += 1
        if self.targets % 20 == 0 or self.outside:
            print(f"targets {self.targets} outside {self.outside}", flush=True)
        super()._on_targets(msg)

    def _publish(self, raw) -> None:  # type: ignore[no-untyped-def]
        fault, self.fault = self.fault, ""
        msg = to_msg(raw, self.step, self.episode)
        if self.cells is not None:
            msg = msg.model_copy(update={"loadcell_n": msg.loadcell_n[: self.cells]})
        if fault == "shape5":
            msg = msg.model_copy(update={"loadcell_n": msg.loadcell_n[:5]})
        elif fault == "backwards":
            msg = msg.model_copy(update={"step": max(0, self.step - 5)})
        if fault == "nan":
            data = msg.model_dump()
            data["muscle_tension_n"][1] = math.nan
            self.bus.publish_raw("hand/raw/sensors", msgpack.packb({"schema": RawSensorsMsg.SCHEMA, "data": data}))
        else:
            self.bus.publish("hand/raw/sensors", msg)
        if fault:
            print(f"sent {fault} step {msg.step}", flush=True)

    def command(self, word: str) -> None:
        with self.lock:
            if word in ("shape5", "nan", "backwards"):
                self.fault = word
            elif word == "restart":
                self.step = 0
            elif word == "info5":
                self.cells, self.step = 5, 0
            elif word == "fix":
                self.cells, self.step = None, 0
        print(f"did {word}", flush=True)


def main() -> None:
    cfg = parse_config(sys.argv[1:], "a faulty bridge")

    def start(bus, cfg, stop):  # type: ignore[no-untyped-def]
        server = FaultyServer(bus, SerialTendonHand(rate_hz=cfg.control.rate_hz), name="faulty")

        def commands() -> None:
            for line in sys.stdin:
                if line.strip():
                    server.command(line.strip())

        server.start()
        threading.Thread(target=commands, daemon=True).start()
        return server.close

    run_service("bridge", start, cfg)


if __name__ == "__main__":
    main()
