"""The bus: typed publish/subscribe, queries and liveliness over Zenoh (or in memory for tests).

Nodes speak key *names* from :mod:`grasp_stabilizer.shared.contracts.keys` and message objects; the bus encodes, decodes,
validates and counts. What it guarantees, so that no node has to:

* a payload that fails to decode (garbage, wrong schema, invalid fields) never reaches a callback:
  it is dropped, counted per ``(key, reason)`` and reported once per kind through ``on_drop``;
* a callback that raises is counted and reported, not silently swallowed by zenoh's thread;
* every queryable finishes its query (a reply or an error reply), so ``get`` never waits out its
  timeout on a bug;
* commands, replies and large payloads go with congestion control BLOCK (never dropped);
* ``close()`` undeclares everything and closes the session (a zenoh session left open hangs exit).

Callbacks run on zenoh's threads: keep them short and hand work to a worker.
"""

from __future__ import annotations

import copy
import json
import logging
import threading
import time
from collections import Counter
from typing import Any, Callable, TypeVar

from grasp_stabilizer.shared.contracts.codec import DecodeError, decode, encode, version
from grasp_stabilizer.shared.contracts.config import BusConfig
from grasp_stabilizer.shared.contracts.keys import TABLE, alive_key, key
from grasp_stabilizer.shared.contracts.msgs import Message

log = logging.getLogger("grasp.bus")
M = TypeVar("M", bound=Message)
#: fields of a newer minor counted by name (ignored_field): at most this many names a key, this long
IGNORED_PER_KEY, IGNORED_NAME_CHARS = 16, 64
#: A query nobody answered is sent once more after this long, s (ZenohBus.query)
UNSERVED_RETRY_S = 0.25


class BusError(RuntimeError):
    """A query got no valid reply, or the bus could not be opened."""


class _Base:
    def __init__(self, prefix: str, on_drop: Callable[[str, str, str], None] | None = None):
        self.prefix = prefix
        self.dropped: Counter[tuple[str, str]] = Counter()
        self.callback_errors: Counter[str] = Counter()
        #: fields of a newer minor version this release does not know, dropped on read
        self.ignored_fields: Counter[tuple[str, str]] = Counter()
        #: queries nobody answered, sent once more (ZenohBus.query)
        self.unserved_retries: Counter[str] = Counter()
        self._reported: set[tuple[str, str]] = set()
        self._on_drop = on_drop
        self._lock = threading.Lock()

    @property
    def hand_id(self) -> str:
        """The hand this bus speaks for (its prefix is ``grasp/<hand_id>/``)."""
        return self.prefix.rstrip("/").rsplit("/", 1)[-1]

    def counters(self) -> dict[str, int]:
        """What the bus refused or saw fail, for a status reply: ``dropped:<key>:<reason>`` per bad
        payload, ``callback_error:<key>`` per handler that raised, ``ignored_field:<key>:<field>`` per
        message of a newer minor version read without a field this release does not know,
        ``unserved_retry:<key>`` per query that nobody answered and was sent once more."""
        with self._lock:
            out = {f"dropped:{k}:{r}": n for (k, r), n in self.dropped.items()}
            out.update({f"callback_error:{k}": n for k, n in self.callback_errors.items()})
            out.update({f"ignored_field:{k}:{f}": n for (k, f), n in self.ignored_fields.items()})
            out.update({f"unserved_retry:{k}": n for k, n in self.unserved_retries.items()})
        return out

    def _decode(self, name: str, payload: bytes, cls: type[M]) -> M:
        """``decode``, counting the fields of a newer minor that were dropped (logged once each)."""
        ignored: list[str] = []
        msg = decode(payload, cls, ignored)
        if ignored:
            with self._lock:
                # the names come from the wire: kept short, and a few per key (the rest counted as one)
                known = {f for k, f in self.ignored_fields if k == name}
                first = []
                for f in ignored:
                    f = f[:IGNORED_NAME_CHARS]
                    if f not in known:
                        f = f if len(known) < IGNORED_PER_KEY else "<more>"
                        if f not in known:
                            known.add(f)
                            first.append(f)
                    self.ignored_fields[(name, f)] += 1
            if first:
                log.warning(
                    "%s: a newer minor version than this release's %s sent %s; read without them (counted as ignored_field)",
                    name,
                    version(cls),
                    ", ".join(first),
                )
        return msg

    def on_drop(self, handler: Callable[[str, str, str], None] | None) -> None:
        """Be told ``(key, reason, detail)`` the first time each kind of bad payload is dropped."""
        self._on_drop = handler

    def _drop(self, name: str, err: DecodeError) -> None:
        with self._lock:
            self.dropped[(name, err.reason)] += 1
            first = (name, err.reason) not in self._reported
            self._reported.add((name, err.reason))
        if first:
            log.warning("dropped a message on %s (%s); further ones of this kind are only counted", name, err)
            if self._on_drop:
                self._on_drop(name, err.reason, str(err))

    def _guard(self, name: str, fn: Callable[[], None]) -> None:
        try:
            fn()
        except Exception:
            with self._lock:
                self.callback_errors[name] += 1
                first = self.callback_errors[name] == 1
            if first:
                log.exception("callback on %s raised; further errors are only counted", name)


def zenoh_config(cfg: BusConfig) -> Any:
    """The Zenoh config of a session: ``cfg.zenoh_config`` (a JSON5 file) first, then every field of
    ``cfg`` over it; the password from the environment variable ``cfg.password_env``."""
    import os

    import zenoh

    if cfg.zenoh_config:
        try:
            conf = zenoh.Config.from_file(cfg.zenoh_config)
        except Exception as err:
            raise BusError(f"cannot read the zenoh config {cfg.zenoh_config}: {err}") from None
    else:
        conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(cfg.mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    conf.insert_json5("transport/link/tx/lease", json.dumps(round(cfg.lease_s * 1000)))
    if cfg.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    if cfg.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    if cfg.mode == "client":
        conf.insert_json5("connect/timeout_ms", json.dumps(cfg.connect_timeout_ms))
    if cfg.tls_root_ca:
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(cfg.tls_root_ca))
    if cfg.user:
        password = os.environ.get(cfg.password_env)
        if not password:
            raise BusError(
                f"bus.user is {cfg.user!r} but the environment variable {cfg.password_env} holding its password is not set"
            )
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(cfg.user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return conf


class RouterUnreachable(BusError):
    """No router answered at any connect endpoint (worth retrying: it may be starting)."""


def _tcp_reachable(endpoint: str, timeout_s: float = 1.0) -> bool | None:
    """Whether a TCP (or TLS) connect to ``endpoint`` succeeds; None for other transports."""
    import socket

    proto, _, addr = endpoint.partition("/")
    if proto not in ("tcp", "tls") or ":" not in addr:
        return None
    host, _, port = addr.split("#")[0].rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            return True
    except (OSError, ValueError):
        return False


def describe_open_failure(cfg: BusConfig, err: Exception) -> BusError:
    """Say why a session would not open: the router unreachable (retry), or reachable but refusing
    us (wrong or missing credentials: retrying will not help) - zenoh reports both the same way."""
    where = f"({cfg.mode}, connect={list(cfg.connect)})"
    if cfg.mode != "client" or not cfg.connect:
        return BusError(f"cannot open the zenoh session {where}: {err}")
    reach = [_tcp_reachable(ep) for ep in cfg.connect]
    if any(r is True for r in reach):
        who = f"user {cfg.user!r}" if cfg.user else "no credentials (bus.user is empty)"
        return BusError(
            f"the router at {', '.join(cfg.connect)} is reachable but refused the session: wrong or missing "
            f"credentials ({who}), or a TLS/transport mismatch - retrying will not help"
        )
    return RouterUnreachable(f"no router reachable at {', '.join(cfg.connect)} {where}")


def open_bus(
    cfg: BusConfig,
    log_fn: Callable[[str], None] | None = None,
    on_drop: Callable[[str, str, str], None] | None = None,
    stop: threading.Event | None = None,
) -> "ZenohBus":
    """Open a :class:`ZenohBus`, retrying an unreachable router with exponential backoff (0.5 s
    doubling to 8 s) for ``cfg.open_retry_s``; any other failure is raised at once. ``stop`` (a
    shutdown signal) ends the waiting."""
    deadline = time.monotonic() + cfg.open_retry_s
    wait, attempt = 0.5, 1
    while True:
        try:
            return ZenohBus(cfg, on_drop)
        except RouterUnreachable as err:
            left = deadline - time.monotonic()
            if left <= 0:
                raise BusError(
                    f"{err}; gave up after {attempt} attempt(s) over {cfg.open_retry_s:g} s (bus.open_retry_s)"
                ) from None
            pause = min(wait, left)
            (log_fn or log.warning)(f"{err}; retrying in {pause:.1f} s (attempt {attempt + 1})")
            if stop is not None and stop.wait(pause):
                raise BusError(f"{err}; stopped while waiting for it") from None
            if stop is None:
                time.sleep(pause)
            wait, attempt = min(wait * 2, 8.0), attempt + 1


class ZenohBus(_Base):
    """The bus over a Zenoh session opened from :class:`grasp_stabilizer.shared.contracts.config.BusConfig`."""

    def __init__(self, cfg: BusConfig, on_drop: Callable[[str, str, str], None] | None = None):
        import zenoh

        super().__init__(cfg.prefix, on_drop)
        self._z = zenoh
        self._express = cfg.express
        conf = zenoh_config(cfg)
        try:
            self.session = zenoh.open(conf)
        except Exception as err:
            raise describe_open_failure(cfg, err) from None
        self._decl: list[Any] = []
        self._pubs: dict[str, Any] = {}
        self._views: dict[str, ZenohBus] = {}
        self._closed = False
        self._is_view = False

    def view(self, hand_id: str) -> "ZenohBus":
        """The same session under another hand's prefix (``grasp/<hand_id>/``): a service that serves
        several hands (the optimizer) speaks to each through its view. Declarations made through a
        view are undeclared when this bus closes; a view's own ``close()`` does nothing."""
        if self._is_view:
            raise ValueError("view() of a view: ask the bus the session was opened with")
        prefix = f"grasp/{hand_id}/"
        if prefix == self.prefix:
            return self
        v = self._views.get(prefix)
        if v is None:
            v = copy.copy(self)  # shares the session, the declaration list and the counters
            v.prefix, v._pubs, v._views, v._is_view = prefix, {}, {}, True
            self._views[prefix] = v
        return v

    # publish / subscribe -------------------------------------------------------------------------
    def publish(self, name: str, msg: Message) -> None:
        spec = TABLE[name]
        if not isinstance(msg, spec.msg):
            raise TypeError(f"{name} carries {spec.msg.__name__}, not {type(msg).__name__}")
        pub = self._pubs.get(name)
        if pub is None:
            # express (bus.express, the default): sent at once in a frame of its own - every message
            # here is small and on a control loop's path; not express, messages put back to back
            # share a frame (Zenoh flushes it when the sender's queue is idle, not on a timer)
            pub = self.session.declare_publisher(
                key(name, self.prefix), congestion_control=self._z.CongestionControl.BLOCK, express=self._express
            )
            self._pubs[name] = pub
        pub.put(encode(msg))

    def publish_raw(self, name: str, payload: bytes) -> None:
        """Put arbitrary bytes on a key (tests of the refusal paths use it)."""
        self.session.put(key(name, self.prefix), payload)

    def subscribe(self, name: str, callback: Callable[[Any], None]) -> Any:
        """Deliver every valid message on ``name`` to ``callback``; returns the subscriber (``undeclare()``)."""
        cls = TABLE[name].msg

        def on_sample(sample: Any) -> None:
            try:
                msg = self._decode(name, sample.payload.to_bytes(), cls)
            except DecodeError as err:
                self._drop(name, err)
                return
            self._guard(name, lambda: callback(msg))

        sub = self.session.declare_subscriber(key(name, self.prefix), on_sample)
        self._decl.append(sub)
        return sub

    # queries ------------------------------------------------------------------------------------------
    def queryable(self, name: str, handler: Callable[[Any], Message]) -> None:
        spec = TABLE[name]
        assert spec.kind == "query" and spec.reply is not None

        def on_query(query: Any) -> None:
            with query:  # always finishes the query
                try:
                    req = self._decode(name, query.payload.to_bytes() if query.payload is not None else b"", spec.msg)
                except DecodeError as err:
                    self._drop(name, err)
                    # said to the querier: whose reading failed (an "upgrade this service" is the server's)
                    query.reply_err(encode_error(f"{spec.owner} could not read the request: {err}"))
                    return
                try:
                    reply = handler(req)
                except Exception as err:
                    with self._lock:
                        self.callback_errors[name] += 1
                    log.exception("queryable %s raised", name)
                    query.reply_err(encode_error(f"{type(err).__name__}: {err}"))
                    return
                query.reply(query.key_expr, encode(reply))

        self._decl.append(self.session.declare_queryable(key(name, self.prefix), on_query))

    def query(self, name: str, request: Message, timeout_s: float = 10.0) -> Any:
        """Send ``request`` to the queryable ``name``; the first valid reply, else :class:`BusError`
        saying what came back and after how long (an error reply is reported the moment it arrives).

        A query on a key that only reads (``KeySpec.reads_only``) that nobody answered at all (the
        reply stream ended early, no reply) is sent once more after ``UNSERVED_RETRY_S``: right
        after a queryable comes back, a query can find no route to it for a moment
        (eclipse-zenoh/zenoh#2767). Only those: a stream also ends without a reply when the
        queryable's session closed while it worked, and a request that acts (collect, train, a
        mode switch) must not be carried out twice."""
        spec = TABLE[name]
        assert spec.kind == "query" and spec.reply is not None
        t0 = time.monotonic()
        errors: list[str] = []
        for attempt in (0, 1):
            left = timeout_s - (time.monotonic() - t0)
            replies = 0
            for r in self.session.get(key(name, self.prefix), payload=encode(request), timeout=max(left, 0.001)):
                replies += 1
                if r.ok is None:
                    errors.append(r.err.payload.to_bytes().decode("utf-8", "replace"))
                    continue
                try:
                    return self._decode(name, r.ok.payload.to_bytes(), spec.reply)
                except DecodeError as err:
                    errors.append(str(err))
            elapsed = time.monotonic() - t0
            unserved = replies == 0 and elapsed < timeout_s * 0.9
            if attempt or not unserved or not spec.reads_only or elapsed + UNSERVED_RETRY_S >= timeout_s * 0.9:
                break
            with self._lock:
                self.unserved_retries[name] += 1
            time.sleep(UNSERVED_RETRY_S)
        raise query_failure(name, errors, time.monotonic() - t0, timeout_s)

    # liveliness -----------------------------------------------------------------------------------
    def declare_alive(self, service: str) -> Any:
        tok = self.session.liveliness().declare_token(alive_key(service, self.prefix))
        self._decl.append(tok)
        return tok

    def alive(self, timeout_s: float = 1.0) -> set[str]:
        """The services whose liveliness tokens are present now."""
        out = set()
        for r in self.session.liveliness().get(alive_key("**", self.prefix), timeout=timeout_s):
            if r.ok is not None:
                out.add(str(r.ok.key_expr).rsplit("/", 1)[-1])
        return out

    def wait_alive(self, services: list[str] | tuple[str, ...], timeout_s: float = 30.0, setting: str = "") -> None:
        """Block until every service in ``services`` has its token up (a liveliness subscriber, not
        polling sleeps); ``setting`` names the config field that sets ``timeout_s``, for the error."""
        want = set(services)
        seen: set[str] = set()
        ev = threading.Event()

        def on_token(sample: Any) -> None:
            name = str(sample.key_expr).rsplit("/", 1)[-1]
            if str(sample.kind).endswith("PUT"):
                seen.add(name)
            else:
                seen.discard(name)
            if want <= seen:
                ev.set()

        sub = self.session.liveliness().declare_subscriber(alive_key("**", self.prefix), on_token, history=True)
        try:
            if not ev.wait(timeout_s):
                raise alive_timeout(want - seen, timeout_s, self.prefix, setting)
        finally:
            sub.undeclare()

    def watch_alive(self, callback: Callable[[str, bool], None]) -> None:
        """Call ``callback(service, up)`` whenever a token appears or disappears."""

        def on_token(sample: Any) -> None:
            callback(str(sample.key_expr).rsplit("/", 1)[-1], str(sample.kind).endswith("PUT"))

        self._decl.append(self.session.liveliness().declare_subscriber(alive_key("**", self.prefix), on_token, history=True))

    def close(self) -> None:
        if self._closed or self._is_view:
            return
        self._closed = True
        for d in reversed(self._decl):
            try:
                d.undeclare()
            except Exception:
                pass
        for p in [*self._pubs.values(), *(q for v in self._views.values() for q in v._pubs.values())]:
            try:
                p.undeclare()
            except Exception:
                pass
        self.session.close()

    def __enter__(self) -> "ZenohBus":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def query_failure(name: str, errors: list[str], elapsed_s: float, timeout_s: float) -> BusError:
    """The error of a query that got no valid reply: the replies' errors, or that nobody serves the
    key (the reply stream ended early), or a time-out - with the real elapsed time."""
    if errors:
        return BusError(f"{name} answered with an error after {elapsed_s:.2f} s: {'; '.join(errors)}")
    if elapsed_s < timeout_s * 0.9:
        return BusError(
            f"no reply on {name} after {elapsed_s:.2f} s: nothing serves it (is {TABLE[name].owner} up, and allowed to serve it?)"
        )
    return BusError(f"no reply on {name} within {timeout_s:g} s (is {TABLE[name].owner} up, and is it busy?)")


def alive_timeout(services: set[str], timeout_s: float, prefix: str, setting: str = "") -> BusError:
    """A wait for liveliness tokens that timed out, naming the tokens and the setting that changes the wait."""
    keys = ", ".join(alive_key(s, prefix) for s in sorted(services))
    return BusError(
        f"services not up within {timeout_s:g} s: {', '.join(sorted(services))} (waited for the liveliness "
        f"token {keys}" + (f"; {setting} sets how long to wait" if setting else "") + ")"
    )


def encode_error(text: str) -> bytes:
    return text.encode("utf-8")


def wait_for(predicate: Callable[[], bool], timeout_s: float, what: str, poll_s: float = 0.005) -> None:
    """Wait for a condition set by a callback (short polls on an in-process flag, not a fixed sleep)."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(poll_s)


class InMemoryBus(_Base):
    """The same interface in one process, for unit tests of nodes: messages go through the codec
    (so refusals behave as on the wire) and are delivered synchronously on the publisher's thread.
    Everything is keyed by the full key, so views of other hands (:meth:`view`) stay apart."""

    def __init__(self, prefix: str = "grasp/test/", on_drop: Callable[[str, str, str], None] | None = None):
        super().__init__(prefix, on_drop)
        self._subs: dict[str, list[Callable[[bytes], None]]] = {}
        self._queryables: dict[str, Callable[[bytes], bytes]] = {}
        self._alive: set[str] = set()  # full liveliness keys
        self._alive_cbs: list[tuple[str, Callable[[str, bool], None]]] = []  # (prefix, callback)
        self._cv = threading.Condition()
        self._views: dict[str, InMemoryBus] = {}

    def view(self, hand_id: str) -> "InMemoryBus":
        """This bus under another hand's prefix (see :meth:`ZenohBus.view`)."""
        prefix = f"grasp/{hand_id}/"
        if prefix == self.prefix:
            return self
        v = self._views.get(prefix)
        if v is None:
            v = copy.copy(self)  # shares the registries
            v.prefix, v._views = prefix, {}
            self._views[prefix] = v
        return v

    def publish(self, name: str, msg: Message) -> None:
        if not isinstance(msg, TABLE[name].msg):
            raise TypeError(f"{name} carries {TABLE[name].msg.__name__}, not {type(msg).__name__}")
        self.publish_raw(name, encode(msg))

    def publish_raw(self, name: str, payload: bytes) -> None:
        for cb in list(self._subs.get(key(name, self.prefix), [])):
            cb(payload)

    def subscribe(self, name: str, callback: Callable[[Any], None]) -> Any:
        cls = TABLE[name].msg

        def on_payload(payload: bytes) -> None:
            try:
                msg = self._decode(name, payload, cls)
            except DecodeError as err:
                self._drop(name, err)
                return
            self._guard(name, lambda: callback(msg))

        k = key(name, self.prefix)
        self._subs.setdefault(k, []).append(on_payload)
        subs = self._subs

        class _Sub:
            def undeclare(self) -> None:
                subs[k].remove(on_payload)

        return _Sub()

    def queryable(self, name: str, handler: Callable[[Any], Message]) -> None:
        spec = TABLE[name]

        def answer(payload: bytes) -> bytes:
            return encode(handler(self._decode(name, payload, spec.msg)))

        self._queryables[key(name, self.prefix)] = answer

    def query(self, name: str, request: Message, timeout_s: float = 10.0) -> Any:
        spec = TABLE[name]
        k = key(name, self.prefix)
        if k not in self._queryables:
            raise query_failure(name, [], 0.0, timeout_s)
        try:
            return self._decode(name, self._queryables[k](encode(request)), spec.reply)  # type: ignore[arg-type]
        except Exception as err:
            raise query_failure(name, [f"{type(err).__name__}: {err}"], 0.0, timeout_s) from None

    def _here(self) -> set[str]:
        return {k.rsplit("/", 1)[-1] for k in self._alive if k.startswith(self.prefix.rstrip("/") + "/alive/")}

    def declare_alive(self, service: str) -> None:
        with self._cv:
            self._alive.add(alive_key(service, self.prefix))
            self._cv.notify_all()
        for prefix, cb in list(self._alive_cbs):
            if prefix == self.prefix:
                cb(service, True)

    def alive(self, timeout_s: float = 1.0) -> set[str]:
        return self._here()

    def wait_alive(self, services: list[str] | tuple[str, ...], timeout_s: float = 30.0, setting: str = "") -> None:
        with self._cv:
            if not self._cv.wait_for(lambda: set(services) <= self._here(), timeout=timeout_s):
                raise alive_timeout(set(services) - self._here(), timeout_s, self.prefix, setting)

    def watch_alive(self, callback: Callable[[str, bool], None]) -> None:
        self._alive_cbs.append((self.prefix, callback))
        for s in self._here():
            callback(s, True)

    def close(self) -> None:
        self._subs.clear()
        self._queryables.clear()
