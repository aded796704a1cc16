"""The chaos run's observer: what reached the driver, and what the hand-IO said, recorded from the
bus as the ``operator`` user (read-only) for the checks of :mod:`devtools.chaos_checks`."""

from __future__ import annotations

import threading
import time
from collections import Counter, defaultdict
from typing import Any


class Observer:
    """Records the bus traffic the checks need, as the ``operator`` user (read-only)."""

    def __init__(self, bus_cfg: Any, cfg: Any):
        self.bus_cfg, self.cfg = bus_cfg, cfg
        self.lock = threading.Lock()
        self.targets: list[tuple[float, int, list[float], int]] = []  # (t, step, target, driver session)
        self.states: list[tuple[float, int, str, str, list[float], int, int]] = []  # t, step, mode, ctrl, u, episode, session
        # (driver session, step) -> {controller: when its command for that step arrived}; the
        # episode each state went out in, and when each state arrived
        self.commands: dict[tuple[int, int], dict[str, float]] = defaultdict(dict)
        self.state_t: dict[tuple[int, int], float] = {}
        self.episode_at: dict[tuple[int, int], int] = {}
        self.versions: set[str] = set()  # model versions named by commands or announced
        self.events: list[tuple[float, int, str]] = []
        self.progress: list[tuple[float, str, int, int, bool, str, str]] = []  # t, job, done, written, finished, error, result
        self.status: list[tuple[float, str, str, int]] = []  # t, mode, controller, accepted
        self.written: dict[str, int] = {}  # dataset -> the most rows it reported in whole parts
        self.poll_errors: Counter[str] = Counter()
        self.limits: dict[int, tuple[list[float], list[float]]] = {}  # session -> (min, max)
        self.session = 0  # driver session: +1 whenever the driver's token goes away
        self.reopens = 0
        self.bus: Any = None
        self._stop = threading.Event()
        self._last_rx = time.monotonic()
        self._thread = threading.Thread(target=self._loop, name="chaos-observer", daemon=True)

    def start(self) -> "Observer":
        self._open()
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)
        if self.bus is not None:
            self.bus.close()

    def _open(self) -> None:
        from grasp_stabilizer.shared.runtime.bus import open_bus

        if self.bus is not None:
            try:
                self.bus.close()
            except Exception:  # noqa: BLE001 - a session of a dead router may not close cleanly
                pass
            self.reopens += 1
        bus = open_bus(self.bus_cfg, stop=self._stop)
        bus.subscribe("hand/raw/targets", self._on_targets)
        bus.subscribe("hand/state", self._on_state)
        bus.subscribe("hand/command", self._on_command)
        bus.subscribe("hand/events", lambda e: self._add(self.events, (time.monotonic(), e.step, e.kind)))
        bus.subscribe("collect/progress", self._on_collect)
        bus.subscribe("train/progress", self._on_progress)
        bus.subscribe("model/announce", lambda a: self.versions.add(a.version))
        bus.watch_alive(self._on_token)
        self.bus = bus
        self._last_rx = time.monotonic()

    def _add(self, where: list[Any], row: tuple[Any, ...]) -> None:
        with self.lock:
            where.append(row)
        self._last_rx = time.monotonic()

    def _on_token(self, service: str, up: bool) -> None:
        if service == "driver" and not up:
            with self.lock:
                self.session += 1

    def _on_targets(self, m: Any) -> None:
        self._add(self.targets, (time.monotonic(), m.step, list(m.target_length_m), self.session))

    def _on_state(self, st: Any) -> None:
        with self.lock:
            self.episode_at[(self.session, st.step)] = st.episode
            self.state_t[(self.session, st.step)] = time.monotonic()
        self._add(self.states, (time.monotonic(), st.step, st.mode, st.controller, list(st.u_applied), st.episode, self.session))

    def _on_command(self, c: Any) -> None:
        with self.lock:
            self.commands[(self.session, c.step)].setdefault(c.controller, time.monotonic())
            if c.model_version:
                self.versions.add(c.model_version)

    def _on_collect(self, p: Any) -> None:
        with self.lock:
            self.written[p.job] = max(self.written.get(p.job, 0), p.written)
        self._on_progress(p)

    def _on_progress(self, p: Any) -> None:
        self._add(self.progress, (time.monotonic(), p.job, p.done, p.written, p.finished, p.error, p.result))

    def _loop(self) -> None:
        from grasp_stabilizer.shared.contracts.msgs import ControlRequest, InfoQuery

        next_info = 0.0
        while not self._stop.wait(0.5):
            try:
                rep = self.bus.query("hand/control", ControlRequest(op="status"), timeout_s=2.0)
                self._add(self.status, (time.monotonic(), rep.mode, rep.controller, int(rep.counters.get("accepted", 0))))
                with self.lock:
                    known = self.session in self.limits
                if not known or time.monotonic() > next_info:
                    info = self.bus.query("hand/raw/info", InfoQuery(), timeout_s=2.0)
                    with self.lock:
                        self.limits[self.session] = (list(info.min_length_m), list(info.max_length_m))
                    next_info = time.monotonic() + 10.0
            except Exception as err:  # noqa: BLE001 - a fault in progress: the next poll tries again
                self.poll_errors[type(err).__name__] += 1
            if time.monotonic() - self._last_rx > 20.0:  # our own link gave up (a router restart): open again
                try:
                    self._open()
                except Exception:  # noqa: BLE001
                    self._last_rx = time.monotonic()
