"""A TCP proxy that delays every byte by a fixed time in each direction (a stand-in for
``tc netem delay`` where the kernel has no netem): ``python delay_proxy.py LISTEN_PORT HOST PORT
DELAY_MS``. Order is kept and throughput is not limited; TLS passes through untouched."""

from __future__ import annotations

import asyncio
import sys
import time


async def pump(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, delay_s: float) -> None:
    q: asyncio.Queue = asyncio.Queue()

    async def deliver() -> None:
        while True:
            due, data = await q.get()
            if data is None:
                break
            wait = due - time.monotonic()
            if wait > 0:
                await asyncio.sleep(wait)
            writer.write(data)
            await writer.drain()
        writer.close()

    task = asyncio.create_task(deliver())
    try:
        while data := await reader.read(65536):
            q.put_nowait((time.monotonic() + delay_s, data))
    finally:
        q.put_nowait((0.0, None))
        await task


async def main(listen: int, host: str, port: int, delay_ms: float) -> None:
    delay = delay_ms / 1000.0

    async def on_client(cr: asyncio.StreamReader, cw: asyncio.StreamWriter) -> None:
        ur, uw = await asyncio.open_connection(host, port)
        await asyncio.gather(pump(cr, uw, delay), pump(ur, cw, delay), return_exceptions=True)

    server = await asyncio.start_server(on_client, "127.0.0.1", listen)
    print(f"delay proxy 127.0.0.1:{listen} -> {host}:{port}, {delay_ms:g} ms each way", flush=True)
    async with server:
        await server.serve_forever()


if __name__ == "__main__":
    asyncio.run(main(int(sys.argv[1]), sys.argv[2], int(sys.argv[3]), float(sys.argv[4])))
