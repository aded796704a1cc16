"""The monitor relay: logs the hand state it sees on the bus into the run's Rerun recording.

The robot image holds no rerun (the robot side stays light), so hand_io there runs unmonitored;
this relay, on the compute side beside the viewer, subscribes to ``hand/state`` and logs the same
rows hand_io would (:func:`~grasp_stabilizer.shared.monitor.log_hand_state`: sensors, command,
``s_keep``, ``L_eval``) plus the project's blueprint. It only listens: as user ``monitor_relay``
the router lets it subscribe and declare its own liveliness token, nothing else.

    grasp-stabilizer monitor-relay --set monitor.sink='"grpc"' --set monitor.url='"rerun+http://viewer:9876/proxy"'
"""

from __future__ import annotations

import queue
import sys
import threading
from typing import Callable

from grasp_stabilizer.shared.contracts.config import Config
from grasp_stabilizer.shared.contracts.msgs import HandState
from grasp_stabilizer.shared.monitor import FLUSH_EVERY_STEPS, Monitor, blueprint, log_hand_state
from grasp_stabilizer.shared.runtime.bus import ZenohBus
from grasp_stabilizer.shared.runtime.service import WorkerNode


class MonitorRelayNode(WorkerNode):
    """Subscribes to the hand state; a worker logs each state (the zenoh callback only queues it)."""

    worker_name = "monitor-relay"

    def __init__(self, bus: ZenohBus, cfg: Config, stop: threading.Event):
        if cfg.monitor.sink == "none":
            raise ValueError("the monitor relay needs a sink: --set monitor.sink='\"grpc\"' (or file)")
        self.bus, self.cfg, self.stop = bus, cfg, stop
        self.mon = Monitor(cfg.monitor, "monitor_relay")
        if self.mon.rec is not None:
            self.mon.submit(lambda rr, rec: rec.send_blueprint(blueprint()), sticky=True)
        # bounded: a relay that falls behind drops monitoring data, never blocks the bus
        self.states: queue.Queue[HandState] = queue.Queue(maxsize=1000)
        self.relayed = 0
        self.dropped = 0
        bus.subscribe("hand/state", self.on_state)

    def on_state(self, st: HandState) -> None:
        try:
            self.states.put_nowait(st)
        except queue.Full:
            self.dropped += 1

    def run(self) -> None:
        n, c_loss = self.cfg.hand.n_muscles, self.cfg.stabilizer.c_loss
        while not self.stop.is_set():
            try:
                st = self.states.get(timeout=0.5)
            except queue.Empty:
                self.mon.flush_rows()
                continue
            log_hand_state(self.mon, st, n, c_loss)
            self.relayed += 1
            if st.step % FLUSH_EVERY_STEPS == 0:
                self.mon.flush_rows()


def start(bus: ZenohBus, cfg: Config, stop: threading.Event) -> Callable[[], None]:
    return MonitorRelayNode(bus, cfg, stop).start().close


def main(argv: list[str] | None = None) -> None:
    from grasp_stabilizer.shared.runtime.service import parse_config, run_service

    cfg = parse_config(argv, "grasp-stabilizer monitor relay: the hand state from the bus into Rerun")
    if cfg.monitor.sink == "none":
        print(
            "monitor_relay: error: it needs a sink, e.g. --set monitor.sink='\"grpc\"' --set monitor.url='\"rerun+http://HOST:9876/proxy\"'",
            file=sys.stderr,
        )
        raise SystemExit(2)
    run_service("monitor_relay", start, cfg)


if __name__ == "__main__":
    main()
