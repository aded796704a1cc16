"""Health check of a service (the containers' ``healthcheck``): exit 0 when its liveliness token
is on the bus, 1 otherwise, with one line saying which.

``python -m grasp_stabilizer.shared.runtime.health <service> [--config FILE] [--set ...]`` - the same config and user as
the service itself, so the check proves the service's own route through the router is up.
"""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> None:
    from grasp_stabilizer.shared.runtime.bus import BusError, ZenohBus
    from grasp_stabilizer.shared.runtime.service import parse_config

    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0].startswith("-"):
        print(
            "usage: python -m grasp_stabilizer.shared.runtime.health <service> [--config FILE] [--set key=value ...]",
            file=sys.stderr,
        )
        raise SystemExit(2)
    service, rest = argv[0], argv[1:]
    cfg = parse_config(rest, f"Health check of {service}")
    try:
        with ZenohBus(cfg.bus) as bus:
            up = service in bus.alive(timeout_s=3.0)
    except BusError as err:
        print(f"{service}: unhealthy: {err}", file=sys.stderr)
        raise SystemExit(1) from None
    print(f"{service}: {'healthy' if up else 'unhealthy: no liveliness token'}")
    raise SystemExit(0 if up else 1)


if __name__ == "__main__":
    main()
