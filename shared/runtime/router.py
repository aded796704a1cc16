"""A Zenoh router as a process (there is no zenohd on PyPI):
``python -m grasp_stabilizer.shared.runtime.router --listen tcp/127.0.0.1:7447`` or, as deployed,
``python -m grasp_stabilizer.shared.runtime.router --config deploy/zenoh/router.json5`` (authentication, access control,
TLS: the same file the ``eclipse/zenoh`` container reads).

Services in client mode connect to it; it relays between them and across machines."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

from grasp_stabilizer.shared.contracts.config import LEASE_S
from grasp_stabilizer.shared.runtime.realtime import MAX_PRIORITY, enter_realtime_and_say


def router_config(config: str | None, listen: list[str], multicast: bool, sets: list[str]):  # type: ignore[no-untyped-def]
    """The router's zenoh config: the file, then ``--listen`` and ``--set key=json5`` over it."""
    import zenoh

    conf = zenoh.Config.from_file(config) if config else zenoh.Config()
    conf.insert_json5("mode", '"router"')
    if not config or multicast:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    if not config:  # (deploy/zenoh/router.json5 says the same)
        conf.insert_json5("transport/link/tx/lease", json.dumps(round(LEASE_S * 1000)))
    if listen or not config:
        conf.insert_json5("listen/endpoints", json.dumps(listen or ["tcp/127.0.0.1:7447"]))
    for item in sets:
        k, sep, v = item.partition("=")
        if not sep:
            raise ValueError(f"--set wants key=json5, got {item!r}")
        conf.insert_json5(k.strip(), v)
    return conf


def main(argv: list[str] | None = None) -> None:
    import zenoh

    ap = argparse.ArgumentParser(description="A Zenoh router for grasp-stabilizer")
    ap.add_argument("--config", default=None, help="zenoh JSON5 config file (e.g. deploy/zenoh/router.json5)")
    ap.add_argument(
        "--listen", action="append", default=[], help="endpoint, e.g. tcp/0.0.0.0:7447 (repeatable; overrides the file's)"
    )
    ap.add_argument("--multicast", action="store_true", help="enable multicast scouting (off by default)")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        help="override a config key, e.g. transport/auth/usrpwd/dictionary_file='\"users.txt\"'",
    )
    ap.add_argument(
        "--realtime-priority",
        type=int,
        default=0,
        metavar="N",
        help="run every thread at SCHED_FIFO priority N (1-98; a router relays the control loop: "
        "control.realtime_priority); 0, the default: normal scheduling",
    )
    args = ap.parse_args(argv)
    if not 0 <= args.realtime_priority <= MAX_PRIORITY:
        ap.error(f"--realtime-priority is 0..{MAX_PRIORITY}")
    # before the session: its threads inherit the policy
    enter_realtime_and_say(args.realtime_priority, "router")
    try:
        conf = router_config(args.config, args.listen, args.multicast, args.set)
    except Exception as err:  # a bad file or key: one line, not a traceback
        print(f"router: error: {err}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = zenoh.open(conf)
    except Exception as err:
        print(f"router: error: cannot start: {err}", file=sys.stderr, flush=True)
        raise SystemExit(1) from None
    try:
        eps = json.loads(conf.get_json("listen/endpoints"))
        print(f"router up on {', '.join(eps) if isinstance(eps, list) else eps}", flush=True)
        stop.wait()
    finally:
        session.close()
    print("router stopped", flush=True)


if __name__ == "__main__":
    main()
