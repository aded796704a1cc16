"""Live monitoring in the Rerun viewer, shared by every service. Never on the control path.

Every process of a run logs into **one recording**: the same application id and recording id
(from the shared config). Sinks, by config: a ``.rrd`` file (each process writes its own part,
``<path>.<service>.rrd``; ``rerun rrd merge`` or :func:`merge_parts` joins them), a viewer reached
with ``connect_grpc`` (``monitor.url``, e.g. ``rerun+http://HOST:9876/proxy``), or ``serve_grpc``
for a viewer that connects later. Timelines: ``step`` (the control step) and ``hand_time``.

Callers hand over plain numbers; a bounded queue and one worker thread build the Rerun archetypes
and log them. When the worker falls behind, monitoring data is dropped (and counted), never
control data. ``rerun`` is imported only when a sink is configured: hand-IO stays light.
"""

from __future__ import annotations

import logging
import queue
import socket
import subprocess
import sys
import threading
import uuid
from pathlib import Path
from typing import Any, Callable
from urllib.parse import urlparse

from grasp_stabilizer.shared.contracts.config import MonitorConfig

__all__ = ["Monitor", "MonitorConfig", "blueprint", "log_hand_state", "merge_parts", "new_recording_id"]

log = logging.getLogger("grasp.monitor")
APPLICATION_ID = "grasp-stabilizer"
#: Per-step rows are sent in bulk every this many control steps (after the command went out).
FLUSH_EVERY_STEPS = 25
#: How often a service looks again for a viewer that was not up when it started, s.
VIEWER_RETRY_S = 5.0


def new_recording_id() -> str:
    return uuid.uuid4().hex


def _reachable(url: str, timeout_s: float = 0.5) -> bool:
    u = urlparse(url)
    host, port = u.hostname, u.port or 9876
    if not host:
        return False
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


class Monitor:
    """A service's handle on the run's recording (a no-op when monitoring is off)."""

    def __init__(self, cfg: MonitorConfig, service: str):
        self.cfg = cfg
        self.service = service
        self.enabled = cfg.sink != "none"
        self.dropped = 0
        self.logged = 0
        self._q: queue.Queue = queue.Queue(maxsize=cfg.queue_size)
        self._rows: dict[str, list[tuple[int, float, list[float]]]] = {}
        self._thread: threading.Thread | None = None
        self.rec: Any = None
        self.part_path: Path | None = None
        self._pending_url: str | None = None  # a viewer to attach to once it is reachable
        self._sticky: list[Callable[[Any, Any], None]] = []  # sent again on attach (the blueprint)
        self._next_try = 0.0
        self.attached_late = False
        if self.enabled:
            self._open()

    def _open(self) -> None:
        try:
            import rerun as rr
        except ImportError:
            # e.g. the robot image (no rerun by design): the service runs, unmonitored, and says so;
            # the compute side's monitor relay logs the hand state from the bus instead
            log.warning(
                "monitor.sink=%s but rerun is not installed here (the viz extra); %s runs unmonitored",
                self.cfg.sink,
                self.service,
            )
            self.enabled = False
            return

        cfg = self.cfg
        rid = cfg.recording_id or new_recording_id()
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=rid)
        sinks: list[Any] = []
        if cfg.sink == "file":
            if not cfg.path:
                raise ValueError("monitor.sink=file needs monitor.path")
            self.part_path = part_path(cfg.path, self.service)
            self.part_path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.part_path)))
        if cfg.sink == "grpc" or (cfg.url and cfg.sink == "file"):
            if _reachable(cfg.url):
                sinks.append(rr.GrpcSink(cfg.url))
            elif sinks:
                # an unreachable viewer never stops or slows the loop: say so once, go on
                log.warning("viewer %s is unreachable; logging to the file only", cfg.url)
            else:
                # a viewer started after the services (a deployment's viewer profile, a viewer
                # opened later on a desk): the worker looks again every VIEWER_RETRY_S and
                # attaches then; until it does, data is dropped (counted), never buffered
                log.warning("viewer %s is unreachable; monitoring data is dropped until it comes up", cfg.url)
                self._pending_url = cfg.url
        if cfg.sink == "serve":
            self.rec.serve_grpc(grpc_port=cfg.serve_port)
        elif sinks:
            self.rec.set_sinks(*sinks)
        elif self._pending_url is None:
            self.enabled = False
            return
        self._thread = threading.Thread(target=self._work, name=f"monitor-{self.service}", daemon=True)
        self._thread.start()

    # --- producer side: cheap, never blocks -----------------------------------------------------------
    def submit(
        self, fn: Callable[[Any, Any], None], step: int | None = None, hand_time_s: float | None = None, sticky: bool = False
    ) -> None:
        """Queue ``fn(rr, rec)`` to run on the worker at the given time point. ``sticky``: also run
        it again when a viewer that was down at start is attached (the blueprint)."""
        if not self.enabled:
            return
        if sticky:
            self._sticky.append(fn)
        try:
            self._q.put_nowait((step, hand_time_s, fn))
        except queue.Full:
            self.dropped += 1

    def scalars(self, entity: str, values: Any, step: int | None = None, hand_time_s: float | None = None) -> None:
        vals = [float(v) for v in (values if hasattr(values, "__len__") else [values])]
        self.submit(lambda rr, rec: rec.log(entity, rr.Scalars(vals)), step, hand_time_s)

    def row(self, entity: str, step: int, hand_time_s: float, values: Any) -> None:
        """Buffer one row of a per-step series; :meth:`flush_rows` sends the buffer in bulk.

        Columnar sends cost a fraction of one log call per row, and the caller chooses when they
        happen (after the command went out, not while the loop waits for it).
        """
        if not self.enabled:
            return
        vals = [float(v) for v in (values if hasattr(values, "__len__") else [values])]
        buf = self._rows.setdefault(entity, [])
        buf.append((int(step), float(hand_time_s), vals))
        if len(buf) >= 1000:  # a caller that never flushes must not grow without bound
            self.flush_rows()

    def flush_rows(self) -> None:
        """Send every buffered row (one ``send_columns`` per entity, on the worker)."""
        if not self.enabled or not self._rows:
            return
        rows, self._rows = self._rows, {}

        def send(rr: Any, rec: Any) -> None:
            import numpy as np

            for entity, buf in rows.items():
                steps = [r[0] for r in buf]
                times = [r[1] for r in buf]
                width = len(buf[0][2])
                flat = np.array([v for r in buf for v in (r[2] + [float("nan")] * (width - len(r[2])))[:width]])
                rec.send_columns(
                    entity,
                    indexes=[rr.TimeColumn("step", sequence=steps), rr.TimeColumn("hand_time", duration=times)],
                    columns=rr.Scalars.columns(scalars=flat).partition([width] * len(buf)),
                )

        self.submit(send)

    def text(
        self, entity: str, message: str, level: str = "INFO", step: int | None = None, hand_time_s: float | None = None
    ) -> None:
        self.submit(lambda rr, rec: rec.log(entity, rr.TextLog(message, level=level)), step, hand_time_s)

    # --- worker ------------------------------------------------------------------------------------------
    def _work(self) -> None:
        import rerun as rr

        rec = self.rec
        while True:
            item = self._q.get()
            if item is None:
                break
            step, t, fn = item
            if self._pending_url is not None and not self._attach(rr, rec):
                self.dropped += 1
                continue
            try:
                if step is not None:
                    rec.set_time("step", sequence=int(step))
                if t is not None:
                    rec.set_time("hand_time", duration=float(t))
                fn(rr, rec)
                self.logged += 1
            except Exception:  # a monitoring bug must never take a service down
                log.exception("monitoring call failed")

    def _attach(self, rr: Any, rec: Any) -> bool:
        """On the worker: connect to the pending viewer if it is up now (looked at every VIEWER_RETRY_S)."""
        import time

        now = time.monotonic()
        if now < self._next_try:
            return False
        self._next_try = now + VIEWER_RETRY_S
        url = self._pending_url
        if url is None or not _reachable(url):
            return False
        rec.set_sinks(rr.GrpcSink(url))
        self._pending_url = None
        self.attached_late = True
        log.warning("viewer %s is up: monitoring %s from now on", url, self.service)
        for fn in self._sticky:
            try:
                fn(rr, rec)
            except Exception:
                log.exception("monitoring call failed")
        return True

    def close(self) -> None:
        """Send what is buffered, drain the queue and flush the sinks."""
        self.flush_rows()
        if self._thread is not None:
            self._q.put(None)
            self._thread.join(timeout=10)
            self._thread = None
        if self.rec is not None:
            try:
                self.rec.flush()
                self.rec.disconnect()
            except Exception:
                pass
        if self.dropped:
            log.warning("monitor %s dropped %d log calls (the worker fell behind)", self.service, self.dropped)


def log_hand_state(mon: Monitor, st: Any, n_muscles: int, c_loss: float, missed: int | None = None) -> None:
    """Buffer one hand state's rows (sensors, command, target, ``L_eval``) in the blueprint's entities.

    hand_io logs each state it publishes; the monitor relay logs the same rows from the bus for a
    robot whose hand_io runs without rerun. ``missed``: hand_io's deadline-miss count, when known.
    """
    if not mon.enabled:
        return
    import numpy as np

    from grasp_stabilizer.shared.model.losses import l_eval

    n, k, t = n_muscles, st.step, st.hand_time_s
    mon.row("hand/F", k, t, st.s[:n])
    mon.row("hand/C", k, t, st.s[n:])
    mon.row("hand/l", k, t, st.i[:n])
    mon.row("hand/l_dot", k, t, st.i[n:])
    mon.row("command/u", k, t, st.u_applied)
    if missed is not None:
        mon.row("timing/deadline_misses", k, t, missed)
    if st.s_keep is not None:
        mon.row("keep/F", k, t, st.s_keep[:n])
        mon.row("keep/C", k, t, st.s_keep[n:])
        mon.row("loss/L_eval", k, t, l_eval(np.array(st.s), np.array(st.s_keep), c_loss))


def part_path(path: str | Path, service: str) -> Path:
    p = Path(path)
    return p.with_name(f"{p.stem}.{service}.rrd")


def merge_parts(path: str | Path, remove: bool = True) -> Path:
    """Join the services' part files of a recording into ``path`` (the ``rerun rrd merge`` CLI)."""
    p = Path(path)
    parts = sorted(p.parent.glob(f"{p.stem}.*.rrd"))
    if not parts:
        raise FileNotFoundError(f"no recording parts beside {p}")
    exe = Path(sys.executable).with_name("rerun")
    cmd = [str(exe) if exe.exists() else "rerun", "rrd", "merge", *map(str, parts), "-o", str(p)]
    subprocess.run(cmd, check=True, capture_output=True)
    if remove:
        for part in parts:
            part.unlink()
    return p


def blueprint() -> Any:
    """The default layout: the hand in 3D beside contact, tension, command and loss panels."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="hand and tool", origin="/sim"),
            rrb.Vertical(
                rrb.TimeSeriesView(name="load cells C vs s_keep", contents=["/hand/C/**", "/keep/C/**"]),
                rrb.TimeSeriesView(name="tensions F vs s_keep", contents=["/hand/F/**", "/keep/F/**"]),
                rrb.TimeSeriesView(name="command u", contents=["/command/**"]),
                rrb.TimeSeriesView(name="loss", contents=["/loss/**"]),
                rrb.TimeSeriesView(name="timing", contents=["/timing/**"]),
            ),
            column_shares=[1, 1],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed"),  # the play bar stays: live data at a glance, the streams on a click
        collapse_panels=False,
    )
