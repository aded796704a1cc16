"""Starting the services as processes (one launch: a router, the services, per hand where several), and the ports they listen on."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from grasp_stabilizer.shared.contracts.config import Config, build_config, save_config, with_overrides
from grasp_stabilizer.shared.contracts.keys import SERVICES


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def listen_port(taken: tuple[int, ...] | list[int] = ()) -> int:
    """A free port for a service to listen on, below Linux's ephemeral range (32768-60999): a port
    from :func:`free_port` lies in that range, and between choosing it and the service binding it,
    any process's outgoing connection may be given it (the service then fails: address in use)."""
    import random

    rng = random.Random()
    for _ in range(200):
        port = rng.randrange(20000, 32768)
        if port in taken:
            continue
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
        return port
    return free_port()  # pragma: no cover - everything below the range taken


@dataclass
class Launch:
    """Processes of a running system, and the bus overrides a client needs to join it."""

    procs: dict[str, subprocess.Popen] = field(default_factory=dict)
    client_overrides: dict[str, Any] = field(default_factory=dict)
    config: Config | None = None  # the resolved config every process was started from
    logs: Path | None = None
    killed: list[str] = field(default_factory=list)  # processes that ignored SIGINT and were killed
    argv: dict[str, list[str]] = field(default_factory=dict)
    restarts: dict[str, int] = field(default_factory=dict)
    _spawn: Callable[[str, list[str]], None] | None = None

    def dead(self) -> list[str]:
        """The processes that have exited."""
        return [n for n, p in self.procs.items() if p.poll() is not None]

    def revive(self) -> list[str]:
        """Start again, with the same arguments, every process that has exited; their names.
        (The caller waits for their liveliness tokens.)"""
        names = self.dead()
        for name in names:
            assert self._spawn is not None
            self._spawn(name, self.argv[name])
            self.restarts[name] = self.restarts.get(name, 0) + 1
        return names

    def start(self, name: str, argv: list[str]) -> None:
        """Start one more process under this launch (its log folder, ``env_of`` and stop rules):
        e.g. a service of another release (``make skew-test``). ``revive`` restarts it too."""
        assert self._spawn is not None
        if name in self.procs and self.procs[name].poll() is None:
            raise ValueError(f"{name} is running already")
        self._spawn(name, argv)

    def stop(self, timeout_s: float = 10.0) -> None:
        """SIGINT to the services, then to the router (so that their last words still have a
        route); SIGKILL whatever is left after ``timeout_s`` (named in ``killed``)."""
        services = [n for n in self.procs if n != "router"]
        for group in (services, ["router"] if "router" in self.procs else []):
            for name in group:
                p = self.procs[name]
                if p.poll() is None:
                    try:
                        os.killpg(p.pid, signal.SIGINT)
                    except ProcessLookupError:
                        pass
            deadline = time.monotonic() + timeout_s
            for name in group:
                p = self.procs[name]
                try:
                    p.wait(timeout=max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    self.killed.append(name)
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait()

    def __enter__(self) -> "Launch":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _stop_with_parent() -> None:
    """In the child before exec (Linux): SIGINT when the launching process dies, so that a killed
    experiment or test never leaves services behind. Elsewhere a no-op."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGINT))  # PR_SET_PDEATHSIG
        except OSError:
            pass


def launch(
    base: Config | dict[str, Any] | None = None,
    services: tuple[str, ...] = SERVICES,
    topology: str = "peer",
    log_dir: str | Path | None = None,
    per_service: dict[str, dict[str, Any]] | None = None,
    router_endpoint: str | None = None,
    router_args: list[str] | None = None,
    env_of: dict[str, dict[str, str]] | None = None,
    prefix_of: dict[str, list[str]] | None = None,
    hands: tuple[str, ...] = (),
) -> Launch:
    """Start ``services`` as their own processes on loopback.

    ``hands``: several hands (hand ids, see :func:`hand_ids`): the robot-side services (sim_hand,
    hand_io) run once per hand, each under its own ``bus.hand_id`` (process ``sim_hand`` for the
    first hand, ``sim_hand@<hand_id>`` for the others), and the optimizer serves them all
    (``optimizer.hands``); the rest run once, for the first hand (where models come from).

    ``topology="peer"``: every process listens on its own free port and connects to all the others
    (peers do not relay for each other). ``"router"``: a router process, every service a client.
    ``router_args``: more arguments for the router (e.g. ``--config deploy/zenoh/router.json5``);
    ``env_of``: extra environment per process (a password); ``prefix_of``: a command to run a
    process under (e.g. ``ip netns exec robot``).
    """
    # one config path: the resolved config, with each process's bus settings, goes to that
    # process as one file (--config); nothing travels as a second set of overrides
    cfg = base if isinstance(base, Config) else build_config(overrides=dict(base or {}))
    out = Launch(config=cfg)
    processes = _processes(services, hands)
    log_path = Path(log_dir) if log_dir else None
    if log_path:
        log_path.mkdir(parents=True, exist_ok=True)
        out.logs = log_path
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}

    def spawn(name: str, argv: list[str]) -> None:
        out.argv[name] = argv
        stdout = open(log_path / f"{name}.log", "a") if log_path else subprocess.DEVNULL
        full = [*(prefix_of or {}).get(name, []), *argv]
        # a new session per process: its group can be signalled without touching ours; and it is
        # told to stop (SIGINT: its orderly shutdown) if this process dies without stopping it
        out.procs[name] = subprocess.Popen(
            full,
            stdout=stdout,
            stderr=subprocess.STDOUT,
            env={**env, **(env_of or {}).get(name, {})},
            start_new_session=True,
            preexec_fn=_stop_with_parent,
        )

    out._spawn = spawn
    try:
        _spawn_all(out, spawn, cfg, processes, topology, router_endpoint, router_args, per_service, log_path)
    except BaseException:
        # interrupted while starting (SIGTERM, Ctrl-C, a bad config): the caller never gets the
        # Launch to stop, so the processes started so far are stopped here, not left behind
        out.stop()
        raise
    return out


def _spawn_all(
    out: Launch,
    spawn: Callable[[str, list[str]], None],
    cfg: Config,
    processes: list[tuple[str, str, dict[str, Any]]],
    topology: str,
    router_endpoint: str | None,
    router_args: list[str] | None,
    per_service: dict[str, dict[str, Any]] | None,
    log_path: Path | None,
) -> None:
    """Start the router (if any) and every process of ``processes``."""
    if topology == "router":
        ep = router_endpoint or f"tcp/127.0.0.1:{listen_port()}"
        rt = (
            ["--realtime-priority", str(cfg.control.realtime_priority)] if cfg.control.realtime_priority else []
        )  # on the control path
        spawn(
            "router", [sys.executable, "-m", "grasp_stabilizer.shared.runtime.router", "--listen", ep, *rt, *(router_args or [])]
        )
        bus_of = lambda name: {"bus.mode": "client", "bus.connect": [ep], "bus.listen": []}  # noqa: E731
        out.client_overrides = {"bus.mode": "client", "bus.connect": [ep]}
    else:
        procs = [*(p for p, _, _ in processes), "client"]
        ports: list[int] = []
        while len(ports) < len(procs):
            ports.append(listen_port(ports))
        eps = {proc: f"tcp/127.0.0.1:{port}" for proc, port in zip(procs, ports)}
        bus_of = lambda name: {
            "bus.mode": "peer",
            "bus.listen": [eps[name]],
            "bus.connect": [e for n, e in eps.items() if n != name],
        }  # noqa: E731
        out.client_overrides = bus_of("client")
    conf_dir = (log_path or Path(tempfile.mkdtemp(prefix="grasp-config-"))) / "config"
    for proc, service, over in processes:
        path = save_config(
            with_overrides(cfg, {**over, **bus_of(proc), **(per_service or {}).get(proc, {})}), conf_dir / f"{proc}.json"
        )
        spawn(proc, [sys.executable, "-m", f"grasp_stabilizer.services.{service}", "--config", str(path)])


#: The services that run once per hand, on the robot side of each (the rest serve every hand).
PER_HAND = ("sim_hand", "hand_io")


def hand_ids(first: str, n: int) -> tuple[str, ...]:
    """``n`` hand ids numbered from ``first``'s stem: ``hand0`` -> hand0, hand1, ...; ``left`` ->
    left, left1, left2, ..."""
    if n < 1:
        raise ValueError(f"at least one hand, got {n}")
    stem = first.rstrip("0123456789")
    base = int(first[len(stem) :]) if first != stem else 0
    return (first, *(f"{stem}{base + k}" for k in range(1, n)))


def _processes(services: tuple[str, ...], hands: tuple[str, ...]) -> list[tuple[str, str, dict[str, Any]]]:
    """(process name, service, config overrides) of every process of a launch."""
    if len(hands) <= 1:
        return [(n, n, {"bus.hand_id": hands[0]} if hands else {}) for n in services]
    out: list[tuple[str, str, dict[str, Any]]] = []
    for n in services:
        if n in PER_HAND:
            # simulated hands on one machine tick at staggered phases (sim_hand.clock_phase)
            out += [
                (
                    n if k == 0 else f"{n}@{h}",
                    n,
                    {"bus.hand_id": h, **({"sim_hand.clock_phase": k / len(hands)} if n == "sim_hand" else {})},
                )
                for k, h in enumerate(hands)
            ]
        else:
            out.append((n, n, {"bus.hand_id": hands[0], **({"optimizer.hands": list(hands)} if n == "optimizer" else {})}))
    return out
