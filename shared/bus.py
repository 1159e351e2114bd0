"""asyncio bus over a real Zenoh session: publish, subscribe, request/reply, liveliness.

Zenoh calls back on its own threads. Payloads are decoded and validated there (off the
event loop) and handed to the loop with ``call_soon_threadsafe``. A payload that fails is
dropped and counted per topic (:class:`shared.codec.DropCounter`), never raised.

Two delivery policies:

- ``latest`` (sensor topics): keep the newest ``depth`` samples; a slow consumer sees fresh
  frames, never a backlog. Overwritten samples are counted in ``Subscription.overwritten``.
- ``queue`` (control topics): keep every sample up to ``depth``; past that the sample is
  dropped *loudly* (error log, ``Subscription.overflowed``), never silently.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import deque
from collections.abc import Awaitable, Callable
from typing import Any, Generic, Literal, TypeVar

from shared.codec import DecodeError, DropCounter, decode, encode
from shared.keys import Keys
from shared.messages import Message
from shared.settings import ZenohSettings

M = TypeVar("M", bound=Message)
R = TypeVar("R", bound=Message)
log = logging.getLogger("eamp.bus")

Policy = Literal["latest", "queue"]


def _expire(waiter: asyncio.Future[None]) -> None:
    """A :meth:`Subscription.get` timer: wake the waiter (it then sees the deadline)."""
    if not waiter.done():
        waiter.set_result(None)


class AliveWatch:
    """The services whose liveliness token is up now, and those seen up at least once (so a
    service that has not appeared yet is not mistaken for one that died)."""

    def __init__(self) -> None:
        self.alive: set[str] = set()
        self.seen: set[str] = set()
        self.subscriber: Any = None  # the liveliness subscriber (Bus.unwatch undeclares it)

    def update(self, name: str, up: bool) -> None:
        if up:
            self.alive.add(name)
            self.seen.add(name)
        else:
            self.alive.discard(name)

    def gone(self, name: str) -> bool:
        """Seen up once and not up now: its session ended or died."""
        return name in self.seen and name not in self.alive


class BusUnavailableError(RuntimeError):
    """The Zenoh session could not be opened (no router reachable, bad endpoint)."""


class QueryError(RuntimeError):
    """A request/reply call got no valid answer."""


class QueryRefusedError(ValueError):
    """Raised by a :meth:`Bus.serve` handler: the request is at fault (unknown scenario,
    busy, another episode); the querier gets the message, the log a warning, no traceback."""


class Subscription(Generic[M]):
    """An async iterator of validated messages from one key expression."""

    def __init__(
        self,
        loop: asyncio.AbstractEventLoop,
        key: str,
        model: type[M],
        drops: DropCounter,
        policy: Policy,
        depth: int,
    ) -> None:
        self.key = key
        self.model = model
        self.policy = policy
        self.depth = depth
        self.last: M | None = None
        self.received = 0
        self.overwritten = 0
        self.overflowed = 0
        self._loop = loop
        self._drops = drops
        self._buf: deque[M] = deque()
        self._waiter: asyncio.Future[None] | None = None
        self._closed = False
        self._zsub: Any = None
        self.callback: Callable[[M], None] | None = None  # see Bus.subscribe
        self.on_drop: Callable[[str, bytes], None] | None = None  # see Bus.subscribe

    # --- zenoh thread -------------------------------------------------------------------
    def _on_sample(self, sample: Any) -> None:
        payload = sample.payload.to_bytes()
        try:
            msg = decode(payload, self.model)
        except DecodeError as exc:
            key = str(sample.key_expr)
            self._drops.drop(key, str(exc))
            if self.on_drop is not None:
                with contextlib.suppress(RuntimeError):  # loop closed during shutdown
                    self._loop.call_soon_threadsafe(self._dropped, key, payload)
            return
        try:
            self._loop.call_soon_threadsafe(self._deliver, msg)
        except RuntimeError:  # loop closed during shutdown
            pass

    # --- event loop ---------------------------------------------------------------------
    def _dropped(self, key: str, payload: bytes) -> None:
        if self._closed or self.on_drop is None:
            return
        try:
            self.on_drop(key, payload)
        except Exception:
            log.exception("drop callback on %s failed", self.key)

    def _deliver(self, msg: M) -> None:
        if self._closed:
            return
        self.received += 1
        self.last = msg
        if self.callback is not None:
            try:
                self.callback(msg)
            except Exception:  # one bad message must not silence the topic
                log.exception("callback on %s failed", self.key)
            return
        if len(self._buf) >= self.depth:
            if self.policy == "latest":
                self._buf.popleft()
                self.overwritten += 1
            else:
                self.overflowed += 1
                log.error("queue full on %s (depth %d): sample dropped", self.key, self.depth)
                return
        self._buf.append(msg)
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(None)

    def __aiter__(self) -> Subscription[M]:
        return self

    async def __anext__(self) -> M:
        while not self._buf:
            if self._closed:
                raise StopAsyncIteration
            self._waiter = self._loop.create_future()
            await self._waiter
        return self._buf.popleft()

    async def get(self, timeout_s: float | None = None) -> M:
        """The next message, or TimeoutError (StopAsyncIteration once closed and empty).

        As ``asyncio.wait_for(self.__anext__(), timeout_s)``, without the task that wait_for
        wraps the wait in: a lockstep world and controller each wait here once per tick, and
        that task cost two more event-loop passes per message. (One difference: a message
        already buffered is returned even with ``timeout_s <= 0``.)"""
        if self._buf:
            return self._buf.popleft()
        if timeout_s is None:
            return await self.__anext__()
        if timeout_s <= 0:
            raise TimeoutError
        deadline = self._loop.time() + timeout_s
        while not self._buf:
            if self._closed:
                raise StopAsyncIteration
            left = deadline - self._loop.time()
            if left <= 0:
                raise TimeoutError
            waiter = self._waiter = self._loop.create_future()
            timer = self._loop.call_later(left, _expire, waiter)
            try:
                await waiter
            finally:
                timer.cancel()
        return self._buf.popleft()

    def pending(self) -> int:
        return len(self._buf)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._zsub is not None:
            try:
                self._zsub.undeclare()
            except Exception:  # session already closed
                pass
            self._zsub = None
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(None)


class Bus:
    """One Zenoh session with typed, asyncio-friendly helpers; use ``async with``."""

    def __init__(self, settings: ZenohSettings | None = None, service: str = "") -> None:
        self.settings = settings or ZenohSettings()
        self.service = service
        self.keys = Keys(self.settings.namespace)
        self.drops = DropCounter()
        self.session: Any = None
        self._publishers: dict[str, Any] = {}
        self._subs: list[Subscription[Any]] = []
        self._undeclare: list[Any] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self.declared_at: float | None = None  # monotonic time of the last subscribe/serve
        self.alive_holds: list[asyncio.Event] = []  # see hold_alive

    async def open(self, timeout_s: float | None = None) -> Bus:
        """Open the session, retrying while no router answers (up to ``timeout_s``, by default
        the settings' ``join_timeout_s``)."""
        import zenoh

        self._loop = asyncio.get_running_loop()
        conf = self.settings.to_config()
        wait_s = self.settings.join_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + wait_s
        while True:
            try:
                self.session = await asyncio.to_thread(zenoh.open, conf)
                return self
            except Exception as exc:
                if time.monotonic() >= deadline:
                    raise BusUnavailableError(
                        f"cannot join the Zenoh bus (mode={self.settings.mode}, "
                        f"connect={self.settings.connect}): {exc}. Start a router with "
                        "`eamp router` or set EAMP_ZENOH__CONNECT / EAMP_ZENOH__MODE."
                    ) from exc
                await asyncio.sleep(0.2)
                conf = self.settings.to_config()

    async def __aenter__(self) -> Bus:
        return await self.open()

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        for sub in self._subs:
            sub.close()
        for ent in [*self._undeclare, *self._publishers.values()]:
            with contextlib.suppress(Exception):
                ent.undeclare()
        self._subs.clear()
        self._undeclare.clear()
        self._publishers.clear()
        if self.session is not None:
            session, self.session = self.session, None
            await asyncio.to_thread(session.close)

    # --- pub/sub ------------------------------------------------------------------------
    def publish(self, key: str, msg: Message) -> None:
        """Encode and put; non-blocking (Zenoh queues the write, and drops a sample a
        congested link cannot take: a reader must keep up)."""
        pub = self._publishers.get(key)
        if pub is None:
            pub = self.session.declare_publisher(key)
            self._publishers[key] = pub
        pub.put(encode(msg))

    def put_raw(self, key: str, payload: bytes) -> None:
        """Put bytes as they are (tests and foreign publishers)."""
        self.session.put(key, payload)

    def subscribe(
        self,
        key: str,
        model: type[M],
        policy: Policy = "queue",
        depth: int | None = None,
        callback: Callable[[M], None] | None = None,
        on_drop: Callable[[str, bytes], None] | None = None,
    ) -> Subscription[M]:
        """Subscribe to ``key``; ``depth`` defaults to 1 for ``latest``, 4096 for ``queue``.

        ``callback``: called on the event loop with every message, in arrival order, instead
        of buffering it (the iterator then stays empty); it saves a task wake-up per message
        on high-rate topics. An exception in it is logged, never raised.

        ``on_drop``: called on the event loop with the sample's key and payload whenever a
        payload on ``key`` does not decode (it is counted in :attr:`drops` either way), so
        that a lockstep reader knows an input it waits for is lost rather than late (and,
        with :func:`shared.codec.payload_tick`, which tick's).
        """
        assert self._loop is not None, "open the bus first"
        depth = depth if depth is not None else (1 if policy == "latest" else 4096)
        self.drops.watch(key)
        sub: Subscription[M] = Subscription(self._loop, key, model, self.drops, policy, depth)
        sub.callback = callback
        sub.on_drop = on_drop
        sub._zsub = self.session.declare_subscriber(key, sub._on_sample)
        self._subs.append(sub)
        self.declared_at = time.monotonic()
        return sub

    def unsubscribe(self, sub: Subscription[Any]) -> None:
        """Undeclare ``sub`` now (its iterator ends); ``close`` does this for the rest."""
        sub.close()
        with contextlib.suppress(ValueError):
            self._subs.remove(sub)

    # --- request/reply ------------------------------------------------------------------
    def serve(
        self,
        key: str,
        request_model: type[M],
        handler: Callable[[M], Awaitable[Message]],
    ) -> Any:
        """Answer queries on ``key`` with ``handler`` run on the event loop; returns the
        queryable, for :meth:`unserve` (``close`` undeclares the rest).

        A request that does not decode gets an error reply naming the problem, as does one
        the handler refuses by raising :class:`QueryRefusedError` (logged as a warning, not as a
        failure) or fails on (logged with its traceback).
        """
        loop = self._loop
        assert loop is not None, "open the bus first"
        self.drops.watch(key)

        async def answer(query: Any, payload: bytes | None) -> None:
            try:
                try:
                    if payload is None:
                        raise DecodeError("empty query payload")
                    req = decode(payload, request_model)
                except DecodeError as exc:
                    self.drops.drop(key, str(exc))
                    query.reply_err(str(exc).encode())
                    return
                try:
                    rep = await handler(req)
                    query.reply(key, encode(rep))
                except QueryRefusedError as exc:
                    log.warning("query on %s refused: %s", key, exc)
                    query.reply_err(str(exc).encode())
                except Exception as exc:
                    log.exception("query handler on %s failed", key)
                    query.reply_err(f"{type(exc).__name__}: {exc}".encode())
            except Exception:  # the reply itself failed (querier gone, session closing)
                log.warning("could not reply to a query on %s", key, exc_info=True)
            finally:
                query.drop()

        def on_query(query: Any) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else None
            try:
                asyncio.run_coroutine_threadsafe(answer(query, payload), loop)
            except RuntimeError:  # loop closed during shutdown: the querier times out
                query.drop()

        queryable = self.session.declare_queryable(key, on_query)
        self._undeclare.append(queryable)
        self.declared_at = time.monotonic()
        return queryable

    def unserve(self, queryable: Any) -> None:
        """Undeclare a queryable of :meth:`serve` now (a world that serves many episodes
        declares its camera queryable per episode)."""
        with contextlib.suppress(ValueError):
            self._undeclare.remove(queryable)
        with contextlib.suppress(Exception):
            queryable.undeclare()

    async def query(
        self, key: str, request: Message, reply_model: type[R], timeout_s: float = 5.0
    ) -> R:
        """Send ``request`` to the queryable on ``key`` and return the first valid reply."""

        def call() -> list[tuple[bool, bytes]]:
            out = []
            for rep in self.session.get(key, payload=encode(request), timeout=timeout_s):
                if rep.ok is not None:
                    out.append((True, rep.ok.payload.to_bytes()))
                else:
                    out.append((False, rep.err.payload.to_bytes()))
            return out

        replies = await asyncio.to_thread(call)
        errors = []
        for ok, data in replies:
            if not ok:
                errors.append(data.decode(errors="replace"))
                continue
            try:
                return decode(data, reply_model)
            except DecodeError as exc:
                errors.append(str(exc))
        raise QueryError(f"no valid reply on {key}: {errors or 'no queryable answered'}")

    # --- liveliness ---------------------------------------------------------------------
    def declare_alive(self, service: str | None = None) -> None:
        """Announce ``{ns}/alive/{service}``; it vanishes when the session ends or dies."""
        name = service or self.service
        self._undeclare.append(self.session.liveliness().declare_token(self.keys.alive(name)))

    def hold_alive(self) -> asyncio.Event:
        """Keep this service's token back (``shared.runtime.serve`` declares it) until the
        returned event is set: for a service that must load its models before it can answer,
        since the world starts an episode as soon as it sees the tokens."""
        ev = asyncio.Event()
        self.alive_holds.append(ev)
        return ev

    def watch_alive(self) -> AliveWatch:
        """Follow the liveliness tokens of the namespace as they come and go (a subscriber with
        history, so no poll can time out and report a live service as gone)."""
        import zenoh

        watch = AliveWatch()

        def on_sample(sample: Any) -> None:
            name = str(sample.key_expr).rsplit("/", 1)[-1]
            watch.update(name, sample.kind == zenoh.SampleKind.PUT)

        watch.subscriber = self.session.liveliness().declare_subscriber(
            self.keys.alive("*"), on_sample, history=True
        )
        self._undeclare.append(watch.subscriber)
        return watch

    def unwatch(self, watch: AliveWatch) -> None:
        """Stop following the tokens for ``watch`` (a world that serves many episodes
        follows them per episode, as a world process of its own does)."""
        with contextlib.suppress(ValueError):
            self._undeclare.remove(watch.subscriber)
        with contextlib.suppress(Exception):
            watch.subscriber.undeclare()

    async def alive_services(self, timeout_s: float = 1.0) -> set[str]:
        """The services whose liveliness token is visible now."""

        def call() -> set[str]:
            found = set()
            for rep in self.session.liveliness().get(self.keys.alive("*"), timeout=timeout_s):
                if rep.ok is not None:
                    found.add(str(rep.ok.key_expr).rsplit("/", 1)[-1])
            return found

        return await asyncio.to_thread(call)
