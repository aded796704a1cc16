"""A TCP proxy that can cut the link without closing a socket, in this process (a thread).

``cut()`` stops moving bytes both ways and holds new connections unconnected; the sockets stay
open, as in a partition on the path (a switch down, a cable pulled), where TCP keeps the
connection and retransmits later and neither end sees a FIN or a reset. ``heal()`` moves them
again, held bytes first, in order. It stands in for an iptables DROP rule or a netem loss of 100 %
(neither needs to exist on the machine, and no root is needed). Zenoh's own tests of a silent
link failure block traffic the same way.
"""

from __future__ import annotations

import asyncio
import socket
import struct
import threading


class CutProxy:
    """Forwards ``127.0.0.1:<port>`` to ``host:upstream_port``; cut and healed from any thread."""

    def __init__(self, host: str, upstream_port: int):
        self.host, self.upstream_port = host, upstream_port
        self._loop = asyncio.new_event_loop()
        self._open = asyncio.Event()
        self.connections = 0
        self._pairs: list[tuple[asyncio.StreamWriter, asyncio.StreamWriter]] = []  # (client's end, upstream end)
        self._held: set[asyncio.StreamWriter] = set()  # upstream ends kept open after their client's was reset
        started = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(started,), name="cut-proxy", daemon=True)
        self._thread.start()
        if not started.wait(30):
            raise RuntimeError("the cut proxy did not start within 30 s")

    def _run(self, started: threading.Event) -> None:
        asyncio.set_event_loop(self._loop)
        self._open.set()
        self._server = self._loop.run_until_complete(asyncio.start_server(self._serve, "127.0.0.1", 0))
        self.port = self._server.sockets[0].getsockname()[1]
        started.set()
        self._loop.run_forever()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await self._open.wait()  # a connection made during a cut waits, unconnected, for the heal
        self.connections += 1
        try:
            up_reader, up_writer = await asyncio.open_connection(self.host, self.upstream_port)
        except OSError:
            writer.close()
            return
        self._pairs.append((writer, up_writer))
        await asyncio.gather(self._pump(reader, up_writer), self._pump(up_reader, writer))

    async def _pump(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                await self._open.wait()
                data = await reader.read(65536)
                if not data:
                    break
                await self._open.wait()  # read just before a cut: held until the heal
                writer.write(data)
                await writer.drain()
        except (ConnectionError, OSError):
            pass
        finally:
            if writer not in self._held:  # a reset client's upstream end stays open, silent
                writer.close()

    def cut(self, reset_client_side: bool = False) -> None:
        """Stop every byte, both ways, until :meth:`heal`; no socket is closed. With
        ``reset_client_side`` the client's ends are reset at once (as when its network interface
        goes, ``docker network disconnect``) while the upstream ends stay open and silent, so
        the client knows at once and the server only when its lease runs out."""

        def do() -> None:
            self._open.clear()
            if reset_client_side:
                for w, up in self._pairs:
                    self._held.add(up)
                    sock = w.get_extra_info("socket")
                    if sock is not None:
                        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))  # RST, not FIN
                    w.transport.abort()
                self._pairs.clear()

        self._loop.call_soon_threadsafe(do)

    def heal(self) -> None:
        self._loop.call_soon_threadsafe(self._open.set)

    def close(self) -> None:
        """Close the listener and every connection (the held ones too), then the loop."""

        async def shut() -> None:
            self._server.close()
            for w in [*self._held, *(x for pair in self._pairs for x in pair)]:
                w.transport.abort()
            tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            self._loop.stop()

        self._loop.call_soon_threadsafe(lambda: self._loop.create_task(shut()))
        self._thread.join(10)
        if not self._thread.is_alive():
            self._loop.close()
