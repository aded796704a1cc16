"""A Zenoh router as a process (there is no zenohd on PyPI): ``python -m shared.router --listen tcp/127.0.0.1:7447``.

Services in client mode connect to it; it relays between them and across machines."""

from __future__ import annotations

import argparse
import json
import signal
import threading


def main(argv: list[str] | None = None) -> None:
    import zenoh

    ap = argparse.ArgumentParser(description="A Zenoh router for grasp-stabilizer")
    ap.add_argument("--listen", action="append", default=[], help="endpoint, e.g. tcp/0.0.0.0:7447 (repeatable)")
    ap.add_argument("--multicast", action="store_true", help="enable multicast scouting (off by default)")
    args = ap.parse_args(argv)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(args.multicast)))
    conf.insert_json5("listen/endpoints", json.dumps(args.listen or ["tcp/127.0.0.1:7447"]))
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = zenoh.open(conf)
    try:
        print(f"router up on {', '.join(args.listen or ['tcp/127.0.0.1:7447'])}", flush=True)
        stop.wait()
    finally:
        session.close()
    print("router stopped", flush=True)


if __name__ == "__main__":
    main()
