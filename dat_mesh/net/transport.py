"""The transport agents, injector and supervisor talk through.

:class:`Transport` is small: ``put``, ``subscribe``, liveliness tokens and watches, ``close``.
:class:`ZenohTransport` implements it on a zenoh session; :class:`MemoryTransport` is its
in-memory twin (several of them share a :class:`MemoryBus`) for unit tests without a router.
Both deliver the same way: handlers run on the asyncio loop that subscribed, never on a
foreign thread.

Delivery bridge. zenoh has no asyncio API: callback subscribers run on zenoh-owned threads.
The callback only appends ``(subscription, key, payload, kind)`` to a deque and, if no
wake-up is pending, schedules ONE ``loop.call_soon_threadsafe`` for the whole burst; the loop
side drains the deque and calls the handlers (at most :data:`MAX_BATCH` per turn, so a flood
does not starve the loop's other tasks). Measured here as ~1.7x faster than one
``call_soon_threadsafe`` per sample; ``asyncio.to_thread(recv)`` is far slower still.

Publishing. ``put`` declares one zenoh publisher per key on first use (or up front with
:meth:`Transport.declare_publisher`) and reuses it. Defaults: reliable, congestion control
DROP, express off (``express=True`` lost ~2 % of samples at 1 kHz here, express off none).
DROP never stalls the publisher - here the asyncio loop - behind a slow or frozen receiver,
but it does lose samples when a queue fills: flooding 20-30k estimates flat out, client mode
lost 0.3-9 % at the router with DROP and none with BLOCK; at steady rates (1 kHz, 6 x 500 Hz)
nothing was lost. BLOCK is not lossless either (zenoh closes a link whose queue stays full
for 5 s). Use ``declare_publisher(key, block=True)`` where a lost sample stalls the run
(lock-step estimates) or is rare and precious (commands, meta).

Direct delivery. :meth:`Transport.subscribe_direct` skips the bridge: the handler runs on the
delivery thread itself (zenoh's Python thread of that subscription; the in-memory twin's
delivery thread), so a message can be acted on without waking the event loop. Such a handler
must do its own locking; :meth:`Transport.loop_handler` gives it a thread-safe way to pass a
sample on to the loop. The lock-step agent drives its round engine this way, and the
supervisor spools the per-round estimates and control values for its recorder.

Callbacks run on a Python thread per subscription (zenoh's default). ``direct=True`` runs
them on zenoh's network thread instead: it was not faster per hop and delivered only
24-31k msg/s (against 70-160k) with heavy loss in peer-mode floods, so it is off by default.

Closing. Always :meth:`Transport.close` (or use the transport as a ``with`` / ``async with``
context manager): a process with a live callback subscriber never exits. ``close`` undeclares
the liveliness tokens first (watchers see them go in ~1 ms, against 2-25 ms for a session
close), then closes the session; calling it twice is harmless.
"""

from __future__ import annotations

import asyncio
import logging
import queue
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Literal, NamedTuple, Self

import zenoh

from dat_mesh.errors import RuntimeFailure
from dat_mesh.net.security import Identity
from dat_mesh.net.zconf import free_port, router_config, scheme_of, tcp_endpoint

log = logging.getLogger(__name__)

SampleKind = Literal["put", "delete"]
#: ``handler(key, payload, kind)``, called on the event loop.
Handler = Callable[[str, bytes, SampleKind], None]
#: ``on_change(key, alive)``, called on the event loop.
LivelinessHandler = Callable[[str, bool], None]

#: Items handed to handlers per loop turn before yielding to other tasks.
MAX_BATCH = 512
#: ... and the longest a turn of handlers may hold the loop [s]. On a starved machine a
#: handler costs ten times what it does on a quiet one: 512 telemetry batches then held the
#: supervisor's loop for half a second a turn, and its timers (a drill's heal) fired seconds
#: late behind the backlog.
TURN_BUDGET = 0.01


class Received(NamedTuple):
    """One sample as put on a :meth:`Transport.subscribe_queue` queue."""

    key: str
    payload: bytes
    kind: SampleKind


# --- loop bridge --------------------------------------------------------------------------------
class Subscription:
    """Handle of a subscription or liveliness watch; ``close()`` stops delivery at once."""

    __slots__ = ("_undeclare", "active", "handler", "keyexpr", "liveliness")

    def __init__(self, keyexpr: str, handler: Handler, liveliness: bool = False) -> None:
        self.keyexpr = keyexpr
        self.handler = handler
        self.liveliness = liveliness
        self.active = True
        self._undeclare: Callable[[], None] | None = None

    def close(self) -> None:
        # Items already queued for this subscription are dropped by the bridge (active False).
        self.active = False
        undeclare, self._undeclare = self._undeclare, None
        if undeclare is not None:
            try:
                undeclare()
            except Exception as e:  # session already closed: nothing left to undeclare
                log.debug("undeclare %s: %s", self.keyexpr, e)

    def __repr__(self) -> str:
        what = "liveliness" if self.liveliness else "subscription"
        return f"<{what} {self.keyexpr!r} {'active' if self.active else 'closed'}>"


class LoopBridge:
    """Hands samples from foreign threads to one asyncio loop, one wake-up per burst."""

    __slots__ = ("_dq", "_loop", "_scheduled", "closed", "coalesce", "delivered")

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._dq: deque[tuple[Subscription, str, bytes, SampleKind]] = deque()
        self._scheduled = False
        self.closed = False
        self.delivered = 0
        #: > 0: wake the loop at most once per this many seconds (what arrives meanwhile is
        #: handled together); 0: at once. See :meth:`Transport.coalesce_deliveries`.
        self.coalesce = 0.0

    @property
    def loop(self) -> asyncio.AbstractEventLoop:
        return self._loop

    def push(self, sub: Subscription, key: str, payload: bytes, kind: SampleKind) -> None:
        """Any thread. deque.append is atomic; the flag is only a hint to save wake-ups:
        the drain clears it *before* emptying the deque, so an item is never stranded."""
        if self.closed:
            return
        self._dq.append((sub, key, payload, kind))
        if not self._scheduled:
            self._scheduled = True
            try:
                self._loop.call_soon_threadsafe(self._drain if not self.coalesce else self._later)
            except RuntimeError:  # the loop is closed: nobody will ever read these
                self.closed = True
                self._dq.clear()

    def _later(self) -> None:
        self._loop.call_later(self.coalesce, self._drain)

    def _drain(self) -> None:
        self._scheduled = False
        dq = self._dq
        n = 0
        until = time.perf_counter() + TURN_BUDGET
        while n < MAX_BATCH and time.perf_counter() < until:
            try:
                sub, key, payload, kind = dq.popleft()
            except IndexError:
                break
            if self.closed:
                dq.clear()
                break
            if not sub.active:
                continue
            n += 1
            try:
                sub.handler(key, payload, kind)
            except Exception:
                log.exception("handler of %r failed on %s", sub, key)
        self.delivered += n
        if dq and not self._scheduled and not self.closed:
            self._scheduled = True
            self._loop.call_soon(self._drain)  # the rest next turn: let other tasks run

    def close(self) -> None:
        self.closed = True
        self._dq.clear()


# --- the interface ------------------------------------------------------------------------------
class Transport(ABC):
    """What agents, the injector and the supervisor need from the network.

    Subscriptions and watches bind to the running asyncio loop of their first call (or the
    ``loop`` given at construction); all handlers run on that loop.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        self._bridge: LoopBridge | None = LoopBridge(loop) if loop is not None else None
        self._subs: list[Subscription] = []
        self._closed = False
        self._lock = threading.Lock()

    # -- abstract ------------------------------------------------------------------------------
    @abstractmethod
    def put(self, key: str, payload: bytes) -> None:
        """Publish ``payload`` on ``key`` (non-blocking with the default DROP policy)."""

    @abstractmethod
    def declare_publisher(
        self, key: str, *, block: bool = False, express: bool = False, priority: str = "data"
    ) -> None:
        """Declare the publisher of ``key`` now, with options; :meth:`put` uses it."""

    @abstractmethod
    def _subscribe(self, sub: Subscription) -> None: ...

    @abstractmethod
    def _subscribe_direct(self, sub: Subscription) -> None: ...

    @abstractmethod
    def _watch(self, sub: Subscription) -> None: ...

    @abstractmethod
    def declare_token(self, key: str) -> Token:
        """Declare a liveliness token; it disappears on undeclare, close or process death."""

    @abstractmethod
    def alive_now(self, keyexpr: str, timeout: float = 1.0) -> set[str]:
        """Blocking query: keys of the liveliness tokens matching ``keyexpr`` right now.

        Pitfall (zenoh 1.10): within ~0.2 s of a session opening, the query can return an
        empty set at once although tokens exist and a watch already reported them. For
        membership, use :meth:`watch_liveliness` (its initial snapshot is reliable).
        """

    @abstractmethod
    def _close_impl(self) -> None: ...

    @abstractmethod
    def session_id(self) -> str:
        """This session's id (zenoh's zid): what a liveliness token says about whose it is."""

    # -- common ------------------------------------------------------------------------------
    @property
    def closed(self) -> bool:
        return self._closed

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeFailure(f"{self!r} is closed")

    def coalesce_deliveries(self, seconds: float) -> None:
        """Hand what arrives to the handlers at most once per ``seconds`` (a listener that
        needs no millisecond latency: the supervisor). Each wake-up of the loop costs more
        than a handler; handled one by one, the supervisor's ~190 samples a second of a
        lock-step run were most of its CPU."""
        self._bridge_for_caller().coalesce = seconds

    def _bridge_for_caller(self) -> LoopBridge:
        try:
            running: asyncio.AbstractEventLoop | None = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if self._bridge is None:
            if running is None:
                raise RuntimeFailure(
                    "subscribe/watch need the asyncio loop that will run the handlers: call "
                    "them from a coroutine, or pass loop= when opening the transport"
                )
            self._bridge = LoopBridge(running)
        elif running is not None and running is not self._bridge.loop:
            # Handlers of earlier subscriptions would still go to the old loop (or nowhere).
            raise RuntimeFailure(f"{self!r} is bound to another event loop; open a new one")
        return self._bridge

    def subscribe(self, keyexpr: str, handler: Handler) -> Subscription:
        """Call ``handler(key, payload, kind)`` on the event loop for each matching sample."""
        self._check_open()
        self._bridge_for_caller()
        sub = Subscription(keyexpr, handler)
        self._subscribe(sub)
        self._subs.append(sub)
        return sub

    def subscribe_direct(self, keyexpr: str, handler: Handler) -> Subscription:
        """Call ``handler(key, payload, kind)`` for each matching sample on the delivery
        thread, not on the event loop (no loop wake-up per sample). The handler must be
        thread-safe; it must not block for long (it holds up that subscription's samples)."""
        self._check_open()
        sub = Subscription(keyexpr, handler)
        self._subscribe_direct(sub)
        self._subs.append(sub)
        return sub

    def loop_handler(self, handler: Handler) -> Handler:
        """A function any thread may call to have ``handler(key, payload, kind)`` run on the
        event loop (through the one-wake-up-per-burst bridge); call from a coroutine."""
        bridge = self._bridge_for_caller()
        sub = Subscription("(forwarded)", handler)
        self._subs.append(sub)
        push = bridge.push

        def forward(key: str, payload: bytes, kind: SampleKind) -> None:
            push(sub, key, payload, kind)

        return forward

    def subscribe_queue(self, keyexpr: str, maxsize: int = 0) -> tuple[Subscription, asyncio.Queue[Received]]:
        """Subscribe into an asyncio queue of :class:`Received`; a full queue drops (logged)."""
        q: asyncio.Queue[Received] = asyncio.Queue(maxsize)

        def handler(key: str, payload: bytes, kind: SampleKind) -> None:
            try:
                q.put_nowait(Received(key, payload, kind))
            except asyncio.QueueFull:
                log.warning("queue of %s is full: sample on %s dropped", keyexpr, key)

        return self.subscribe(keyexpr, handler), q

    def watch_liveliness(self, keyexpr: str, on_change: LivelinessHandler) -> Subscription:
        """Call ``on_change(key, alive)`` on the event loop when a matching token appears or
        disappears; tokens already alive are reported first (``alive=True``)."""
        self._check_open()
        self._bridge_for_caller()

        def handler(key: str, _payload: bytes, kind: SampleKind) -> None:
            on_change(key, kind == "put")

        sub = Subscription(keyexpr, handler, liveliness=True)
        self._watch(sub)
        self._subs.append(sub)
        return sub

    def close(self) -> None:
        """Undeclare everything and close the session; safe to call twice."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        for sub in self._subs:
            sub.active = False
        if self._bridge is not None:
            self._bridge.close()
        try:
            self._close_impl()
        finally:
            self._subs.clear()

    async def aclose(self) -> None:
        """Same as :meth:`close` (which does not await, so cancellation cannot cut it short)."""
        self.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


class Token:
    """A declared liveliness token; ``close()`` undeclares it (idempotent)."""

    __slots__ = ("_undeclare", "key")

    def __init__(self, key: str, undeclare: Callable[[], None]) -> None:
        self.key = key
        self._undeclare: Callable[[], None] | None = undeclare

    @property
    def alive(self) -> bool:
        return self._undeclare is not None

    def close(self) -> None:
        undeclare, self._undeclare = self._undeclare, None
        if undeclare is not None:
            try:
                undeclare()
            except Exception as e:  # the session is already closed: the token went with it
                log.debug("undeclare token %s: %s", self.key, e)

    def __repr__(self) -> str:
        return f"<token {self.key!r} {'alive' if self.alive else 'undeclared'}>"


# --- zenoh -----------------------------------------------------------------------------------
_PRIORITIES = {
    "real_time": zenoh.Priority.REAL_TIME,
    "interactive_high": zenoh.Priority.INTERACTIVE_HIGH,
    "interactive_low": zenoh.Priority.INTERACTIVE_LOW,
    "data_high": zenoh.Priority.DATA_HIGH,
    "data": zenoh.Priority.DATA,
    "data_low": zenoh.Priority.DATA_LOW,
    "background": zenoh.Priority.BACKGROUND,
}
_PUT = zenoh.SampleKind.PUT


def _zenoh_error(what: str, e: Exception) -> RuntimeFailure:
    return RuntimeFailure(f"{what}: {' '.join(str(e).split())[:300]}")


class ZenohTransport(Transport):
    """:class:`Transport` over a zenoh session (see :mod:`dat_mesh.net.zconf` for configs)."""

    def __init__(
        self,
        session: zenoh.Session,
        loop: asyncio.AbstractEventLoop | None = None,
        *,
        direct: bool = False,
    ) -> None:
        super().__init__(loop)
        self.session = session
        self.direct = direct
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._tokens: list[Token] = []

    @classmethod
    def open(
        cls,
        config: zenoh.Config,
        loop: asyncio.AbstractEventLoop | None = None,
        *,
        direct: bool = False,
    ) -> ZenohTransport:
        """Open a session with ``config``; zenoh errors become :class:`RuntimeFailure`.

        ``direct=True`` runs the sample callbacks on zenoh's network thread instead of a
        per-subscriber Python thread (zenoh's unstable ``Callback(indirect=False)``).
        """
        try:
            session = zenoh.open(config)
        except zenoh.ZError as e:
            raise _zenoh_error("cannot open a zenoh session", e) from e
        return cls(session, loop, direct=direct)

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"<ZenohTransport {self.session.zid()} {state}, {len(self._subs)} subscriptions>"

    def info(self) -> dict[str, Any]:
        """zid, connected routers and peers (useful to check that peers meshed)."""
        i = self.session.info
        return {
            "zid": str(i.zid()),
            "routers": [str(z) for z in i.routers_zid()],
            "peers": [str(z) for z in i.peers_zid()],
        }

    def declare_publisher(
        self, key: str, *, block: bool = False, express: bool = False, priority: str = "data"
    ) -> None:
        self._check_open()
        if priority not in _PRIORITIES:
            raise RuntimeFailure(f"priority {priority!r}: expected one of {list(_PRIORITIES)}")
        old = self._pubs.pop(key, None)
        if old is not None:
            old.undeclare()
        try:
            self._pubs[key] = self.session.declare_publisher(
                key,
                congestion_control=(zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP),
                express=express,
                priority=_PRIORITIES[priority],
            )
        except zenoh.ZError as e:
            raise _zenoh_error(f"cannot declare a publisher on {key!r}", e) from e

    def put(self, key: str, payload: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            self.declare_publisher(key)
            pub = self._pubs[key]
        try:
            pub.put(payload)
        except zenoh.ZError as e:
            raise _zenoh_error(f"put on {key!r}", e) from e

    def _callback(self, sub: Subscription) -> Any:
        bridge = self._bridge
        assert bridge is not None
        push = bridge.push

        def on_sample(sample: zenoh.Sample) -> None:  # zenoh thread
            push(
                sub,
                str(sample.key_expr),
                sample.payload.to_bytes(),
                "put" if sample.kind == _PUT else "delete",
            )

        if self.direct:
            return zenoh.handlers.Callback(on_sample, indirect=False)
        return on_sample

    def _subscribe_direct(self, sub: Subscription) -> None:
        handler = sub.handler

        def on_sample(sample: zenoh.Sample) -> None:  # zenoh's thread of this subscription
            if not sub.active:
                return
            try:
                handler(str(sample.key_expr), sample.payload.to_bytes(),
                        "put" if sample.kind == _PUT else "delete")
            except Exception:
                log.exception("direct handler of %r failed", sub)

        try:
            zsub = self.session.declare_subscriber(sub.keyexpr, on_sample)
        except zenoh.ZError as e:
            raise _zenoh_error(f"cannot subscribe to {sub.keyexpr!r}", e) from e
        sub._undeclare = zsub.undeclare

    def _subscribe(self, sub: Subscription) -> None:
        try:
            zsub = self.session.declare_subscriber(sub.keyexpr, self._callback(sub))
        except zenoh.ZError as e:
            raise _zenoh_error(f"cannot subscribe to {sub.keyexpr!r}", e) from e
        sub._undeclare = zsub.undeclare

    def _watch(self, sub: Subscription) -> None:
        try:
            zsub = self.session.liveliness().declare_subscriber(
                sub.keyexpr, self._callback(sub), history=True
            )
        except zenoh.ZError as e:
            raise _zenoh_error(f"cannot watch liveliness of {sub.keyexpr!r}", e) from e
        sub._undeclare = zsub.undeclare

    def declare_token(self, key: str) -> Token:
        self._check_open()
        try:
            ztok = self.session.liveliness().declare_token(key)
        except zenoh.ZError as e:
            raise _zenoh_error(f"cannot declare liveliness token {key!r}", e) from e
        tok = Token(key, ztok.undeclare)
        self._tokens.append(tok)
        return tok

    def alive_now(self, keyexpr: str, timeout: float = 1.0) -> set[str]:
        self._check_open()
        try:
            replies = self.session.liveliness().get(keyexpr, timeout=timeout)
            return {str(r.ok.key_expr) for r in replies if r.ok is not None}
        except zenoh.ZError as e:
            raise _zenoh_error(f"liveliness query {keyexpr!r}", e) from e

    def session_id(self) -> str:
        return str(self.session.info.zid())

    def _close_impl(self) -> None:
        for tok in self._tokens:
            tok.close()
        self._tokens.clear()
        for sub in self._subs:
            sub.close()
        for pub in self._pubs.values():
            try:
                pub.undeclare()
            except zenoh.ZError:
                pass
        self._pubs.clear()
        try:
            self.session.close()
        except zenoh.ZError as e:
            log.debug("session close: %s", e)


# --- embedded router -----------------------------------------------------------------------------
@dataclass
class RouterHandle:
    """An embedded router-mode zenoh session listening on ``endpoint``."""

    session: zenoh.Session
    host: str
    port: int
    scheme: str = "tcp"
    endpoint: str = field(init=False)

    def __post_init__(self) -> None:
        self.endpoint = tcp_endpoint(self.port, self.host, self.scheme)

    @property
    def closed(self) -> bool:
        return self.session.is_closed()

    def close(self) -> None:
        """Close the router session; idempotent."""
        if not self.session.is_closed():
            try:
                self.session.close()
            except zenoh.ZError as e:
                log.debug("router close: %s", e)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(self, *_exc: object) -> None:
        self.close()


def open_router(
    port: int | None = None,
    host: str = "127.0.0.1",
    *,
    lease_ms: int = 1000,
    override: str | Path | None = None,
    identity: Identity | None = None,
) -> RouterHandle:
    """Open an embedded router on ``tcp/<host>:<port>`` (a free port if ``port`` is None);
    with ``identity``, on ``tls/<host>:<port>`` with mutual TLS and that identity's ACL.

    Raises :class:`RuntimeFailure` if it cannot listen (zenoh reports a taken port at open).
    """
    if port is None:
        port = free_port(host)
    config = router_config(port, host, lease_ms=lease_ms, override=override, identity=identity)
    try:
        session = zenoh.open(config)
    except zenoh.ZError as e:
        raise _zenoh_error(f"cannot open a zenoh router on {host}:{port}", e) from e
    return RouterHandle(session, host, port, scheme_of(identity))


# --- in-memory twin -----------------------------------------------------------------------------
class MemoryBus:
    """The shared 'network' of :class:`MemoryTransport` instances, thread-safe.

    Key expressions match exactly as in zenoh (it uses ``zenoh.KeyExpr.intersects``).
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subs: list[tuple[MemoryTransport, Subscription]] = []
        self._watches: list[tuple[MemoryTransport, Subscription]] = []
        self._tokens: dict[str, int] = {}  # key -> number of live declarations
        self._match: dict[tuple[str, str], bool] = {}
        self.puts = 0

    def matches(self, keyexpr: str, key: str) -> bool:
        hit = self._match.get((keyexpr, key))
        if hit is None:
            try:
                hit = zenoh.KeyExpr(keyexpr).intersects(zenoh.KeyExpr(key))
            except zenoh.ZError as e:
                raise _zenoh_error(f"invalid key expression {keyexpr!r} / {key!r}", e) from e
            if len(self._match) < 100_000:
                self._match[(keyexpr, key)] = hit
        return hit

    def _deliver(
        self,
        pairs: list[tuple[MemoryTransport, Subscription]],
        key: str,
        payload: bytes,
        kind: SampleKind,
    ) -> None:
        for t, sub in pairs:
            if not sub.active or not self.matches(sub.keyexpr, key):
                continue
            if sub in t._direct_subs:
                t._direct.push(sub, key, payload, kind)
            elif t._bridge is not None:
                t._bridge.push(sub, key, payload, kind)

    def publish(self, key: str, payload: bytes) -> None:
        with self._lock:
            pairs = list(self._subs)
            self.puts += 1
        self._deliver(pairs, key, payload, "put")

    def add_sub(self, t: MemoryTransport, sub: Subscription) -> None:
        with self._lock:
            self._subs.append((t, sub))

    def add_watch(self, t: MemoryTransport, sub: Subscription) -> None:
        with self._lock:
            self._watches.append((t, sub))
            alive = [k for k in self._tokens]
        for key in alive:  # history: tokens already alive
            if self.matches(sub.keyexpr, key) and t._bridge is not None:
                t._bridge.push(sub, key, b"", "put")

    def remove(self, sub: Subscription) -> None:
        with self._lock:
            self._subs = [p for p in self._subs if p[1] is not sub]
            self._watches = [p for p in self._watches if p[1] is not sub]

    def token(self, key: str, alive: bool) -> None:
        with self._lock:
            n = self._tokens.get(key, 0) + (1 if alive else -1)
            changed = (n == 1) if alive else (n == 0)
            if n > 0:
                self._tokens[key] = n
            else:
                self._tokens.pop(key, None)
            pairs = list(self._watches)
        if changed:
            self._deliver(pairs, key, b"", "put" if alive else "delete")

    def alive(self, keyexpr: str) -> set[str]:
        with self._lock:
            keys = list(self._tokens)
        return {k for k in keys if self.matches(keyexpr, k)}


class _DeliveryThread:
    """The in-memory twin of zenoh's subscriber thread: direct handlers run here, in order,
    never on the publisher's thread (a handler that publishes must not re-enter another)."""

    def __init__(self, name: str) -> None:
        self._q: queue.SimpleQueue[tuple[Subscription, str, bytes, SampleKind] | None] = \
            queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._name = name
        self._start_lock = threading.Lock()

    def push(self, sub: Subscription, key: str, payload: bytes, kind: SampleKind) -> None:
        with self._start_lock:
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
                self._thread.start()
        self._q.put((sub, key, payload, kind))

    def _run(self) -> None:
        while (item := self._q.get()) is not None:
            sub, key, payload, kind = item
            if sub.active:
                try:
                    sub.handler(key, payload, kind)
                except Exception:
                    log.exception("direct handler of %r failed on %s", sub, key)

    def close(self) -> None:
        with self._start_lock:
            t, self._thread = self._thread, None
        if t is not None:
            self._q.put(None)
            if t is not threading.current_thread():
                t.join(5.0)


class MemoryTransport(Transport):
    """In-memory twin of :class:`ZenohTransport`: same interface, same delivery path."""

    def __init__(self, bus: MemoryBus, loop: asyncio.AbstractEventLoop | None = None) -> None:
        super().__init__(loop)
        self.bus = bus
        self._tokens: list[Token] = []
        self.publishers: dict[str, dict[str, Any]] = {}
        self._direct = _DeliveryThread(f"memory-delivery-{id(self):x}")
        self._direct_subs: set[Subscription] = set()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"<MemoryTransport {id(self):#x} {state}, {len(self._subs)} subscriptions>"

    def declare_publisher(
        self, key: str, *, block: bool = False, express: bool = False, priority: str = "data"
    ) -> None:
        self._check_open()
        if priority not in _PRIORITIES:
            raise RuntimeFailure(f"priority {priority!r}: expected one of {list(_PRIORITIES)}")
        self.bus.matches(key, key)  # validates the key like zenoh would
        self.publishers[key] = {"block": block, "express": express, "priority": priority}

    def put(self, key: str, payload: bytes) -> None:
        self._check_open()
        if key not in self.publishers:
            self.declare_publisher(key)
        self.bus.publish(key, bytes(payload))

    def _subscribe(self, sub: Subscription) -> None:
        self.bus.matches(sub.keyexpr, sub.keyexpr)
        self.bus.add_sub(self, sub)
        sub._undeclare = lambda: self.bus.remove(sub)

    def _subscribe_direct(self, sub: Subscription) -> None:
        self.bus.matches(sub.keyexpr, sub.keyexpr)
        self._direct_subs.add(sub)
        self.bus.add_sub(self, sub)
        sub._undeclare = lambda: self.bus.remove(sub)

    def _watch(self, sub: Subscription) -> None:
        self.bus.matches(sub.keyexpr, sub.keyexpr)
        self.bus.add_watch(self, sub)
        sub._undeclare = lambda: self.bus.remove(sub)

    def declare_token(self, key: str) -> Token:
        self._check_open()
        self.bus.matches(key, key)
        self.bus.token(key, True)
        tok = Token(key, lambda: self.bus.token(key, False))
        self._tokens.append(tok)
        return tok

    def alive_now(self, keyexpr: str, timeout: float = 1.0) -> set[str]:
        self._check_open()
        return self.bus.alive(keyexpr)

    def session_id(self) -> str:
        return f"mem{id(self):x}"

    def _close_impl(self) -> None:
        for tok in self._tokens:
            tok.close()
        self._tokens.clear()
        for sub in self._subs:
            sub.close()
        self._direct.close()
