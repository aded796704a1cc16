"""A TCP proxy that delays every byte by a fixed time in each direction (a stand-in for
``tc netem delay`` where the kernel has no netem): ``python delay_proxy.py LISTEN_PORT HOST PORT
DELAY_MS``. Order is kept and throughput is not limited; TLS passes through untouched.

It measures what it does: for every chunk, the time from its read to its write on the other side.
On SIGTERM it prints one JSON line, ``{"chunks": N, "delay_ms": {"min", "median", "p99", "max"}}``,
and exits, so a test can check that the delay was the one stated (never less; late by how much
under load) instead of trusting it. Unlike netem it delays a byte stream, not packets: a chunk
read late (the proxy itself waiting for a core) goes out late, never early."""

from __future__ import annotations

import asyncio
import json
import signal
import statistics
import sys
import time

DELAYS_MS: list[float] = []


async def pump(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, delay_s: float) -> None:
    q: asyncio.Queue = asyncio.Queue()

    async def deliver() -> None:
        while True:
            read_at, data = await q.get()
            if data is None:
                break
            wait = read_at + delay_s - time.monotonic()
            if wait > 0:
                await asyncio.sleep(wait)
            writer.write(data)
            DELAYS_MS.append((time.monotonic() - read_at) * 1e3)
            await writer.drain()
        writer.close()

    task = asyncio.create_task(deliver())
    try:
        while data := await reader.read(65536):
            q.put_nowait((time.monotonic(), data))
    finally:
        q.put_nowait((0.0, None))
        await task


def summary() -> dict:
    d = sorted(DELAYS_MS)
    if not d:
        return {"chunks": 0, "delay_ms": None}
    return {
        "chunks": len(d),
        "delay_ms": {"min": d[0], "median": statistics.median(d), "p99": d[min(len(d) - 1, int(0.99 * len(d)))], "max": d[-1]},
    }


async def main(listen: int, host: str, port: int, delay_ms: float) -> None:
    delay = delay_ms / 1000.0
    done = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, done.set)

    async def on_client(cr: asyncio.StreamReader, cw: asyncio.StreamWriter) -> None:
        ur, uw = await asyncio.open_connection(host, port)
        await asyncio.gather(pump(cr, uw, delay), pump(ur, cw, delay), return_exceptions=True)

    server = await asyncio.start_server(on_client, "127.0.0.1", listen)
    print(f"delay proxy 127.0.0.1:{listen} -> {host}:{port}, {delay_ms:g} ms each way", flush=True)
    async with server:
        await done.wait()
    print(json.dumps(summary()), flush=True)


if __name__ == "__main__":
    asyncio.run(main(int(sys.argv[1]), sys.argv[2], int(sys.argv[3]), float(sys.argv[4])))
