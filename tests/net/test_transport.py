"""Transport: real zenoh on loopback (embedded router, peer and client mode) and the in-memory
twin, run through the same test bodies; liveliness across process death; zenoh configs."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Awaitable, Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from dat_mesh.errors import RuntimeFailure, ScenarioError
from dat_mesh.net.transport import (
    LoopBridge,
    MemoryBus,
    MemoryTransport,
    Received,
    RouterHandle,
    Subscription,
    Transport,
    ZenohTransport,
    open_router,
)
from dat_mesh.net.zconf import agent_config, free_port, load_override, router_config
from dat_mesh.protocol.keyexpr import RunKeys
from dat_mesh.protocol.wire import decode_key, encode_estimate

ROOT = Path(__file__).resolve().parents[2]
KEYS = RunKeys("t1")
BACKENDS = ["memory", "zenoh-peer", "zenoh-client"]


def run(coro: Awaitable[Any], timeout: float = 20.0) -> Any:
    async def bounded() -> Any:
        return await asyncio.wait_for(coro, timeout)

    return asyncio.run(bounded())


async def until(
    pred: Callable[[], bool],
    timeout: float = 5.0,
    action: Callable[[], None] | None = None,
    every: float = 0.02,
) -> bool:
    """Poll ``pred`` (doing ``action`` each time) until true or ``timeout``; never busy."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if action is not None:
            action()
        if pred():
            return True
        await asyncio.sleep(every)
    return pred()


@pytest.fixture
def router() -> Iterator[RouterHandle]:
    r = open_router()
    try:
        yield r
    finally:
        r.close()


Factory = Callable[[], Transport]


@pytest.fixture(params=BACKENDS)
def make(request: pytest.FixtureRequest) -> Iterator[Factory]:
    """A factory of connected transports of one backend; all closed at teardown."""
    opened: list[Transport] = []
    backend: str = request.param
    if backend == "memory":
        bus = MemoryBus()

        def factory() -> Transport:
            opened.append(MemoryTransport(bus))
            return opened[-1]
    else:
        r: RouterHandle = request.getfixturevalue("router")
        mode = backend.split("-")[1]

        def factory() -> Transport:
            opened.append(ZenohTransport.open(agent_config(r.endpoint, mode)))  # type: ignore[arg-type]
            return opened[-1]

    try:
        yield factory
    finally:
        for t in opened:
            t.close()


async def handshake(a: Transport, key: str, got: list[Any]) -> None:
    """Publish probes until the subscriber sees one (zenoh spreads declarations
    asynchronously), then forget them."""
    assert await until(lambda: bool(got), 10.0, action=lambda: a.put(key, b"probe"))
    await asyncio.sleep(0.05)
    got.clear()


# --- same body, every backend ------------------------------------------------------------------
@pytest.mark.timeout(30)
def test_pubsub_round_trip(make: Factory) -> None:
    a, b = make(), make()

    async def body() -> None:
        got: list[tuple[str, bytes, str]] = []
        b.subscribe(KEYS.est_all(), lambda k, p, kind: got.append((k, p, kind)))
        await handshake(a, KEYS.est(1), got)
        n = 300
        for i in range(n):
            a.put(KEYS.est(1), encode_estimate(1, i, i * 0.01, i, [float(i), 0.0]))
        assert await until(lambda: len(got) >= n, 10.0)
        await asyncio.sleep(0.05)
        assert len(got) == n
        assert {k for k, _, _ in got} == {"dat/t1/est/1"}
        assert {kind for _, _, kind in got} == {"put"}
        msgs = [decode_key(k, p, dim=2) for k, p, _ in got]
        assert [m.k for m in msgs] == list(range(n))  # in order, none lost
        assert msgs[7].x == [7.0, 0.0]

    run(body())


@pytest.mark.timeout(30)
def test_handlers_run_on_the_loop_thread(make: Factory) -> None:
    a, b = make(), make()

    async def body() -> None:
        threads: set[int] = set()
        got: list[bytes] = []

        def h(_k: str, p: bytes, _kind: str) -> None:
            threads.add(threading.get_ident())
            got.append(p)

        b.subscribe(KEYS.ctrl(2), h)
        await handshake(a, KEYS.ctrl(2), got)
        a.put(KEYS.ctrl(2), b"x")
        assert await until(lambda: got == [b"x"])
        assert threads == {threading.get_ident()}

    run(body())


@pytest.mark.timeout(30)
def test_direct_handlers_run_on_the_delivery_thread_and_forward_to_the_loop(make: Factory) -> None:
    """subscribe_direct: the handler runs off the loop, in order, none lost; loop_handler
    hands a sample from that thread back to the loop; close stops both."""
    a, b = make(), make()

    async def body() -> None:
        loop_thread = threading.get_ident()
        threads: set[int] = set()
        got: list[int] = []
        on_loop: list[tuple[int, bool]] = []
        forward = b.loop_handler(
            lambda k, p, kind: on_loop.append((int(p), threading.get_ident() == loop_thread)))

        def h(k: str, p: bytes, kind: str) -> None:
            threads.add(threading.get_ident())
            if p != b"probe":
                got.append(int(p))
                if int(p) % 100 == 0:
                    forward(k, p, kind)

        sub = b.subscribe_direct(KEYS.ctrl(3), h)
        assert await until(lambda: bool(threads), 10.0, action=lambda: a.put(KEYS.ctrl(3), b"probe"))
        await asyncio.sleep(0.05)
        n = 500
        for i in range(n):
            a.put(KEYS.ctrl(3), str(i).encode())
        assert await until(lambda: len(got) >= n and len(on_loop) >= 5, 10.0)
        assert got == list(range(n))
        assert loop_thread not in threads
        assert on_loop == [(i, True) for i in range(0, n, 100)]
        sub.close()
        a.put(KEYS.ctrl(3), b"9999")
        await asyncio.sleep(0.2)
        assert got[-1] == n - 1

    run(body())


@pytest.mark.timeout(30)
def test_wildcards_own_messages_and_queue(make: Factory) -> None:
    a, b = make(), make()

    async def body() -> None:
        sub, q = b.subscribe_queue(KEYS.everything())
        own: list[str] = []
        a.subscribe(KEYS.tel_all(), lambda k, _p, _kind: own.append(k))  # its own puts too
        probes: list[str] = []
        b.subscribe(KEYS.tel(1), lambda k, _p, _kind: probes.append(k))
        await handshake(a, KEYS.tel(1), probes)
        while not q.empty():
            q.get_nowait()
        own.clear()
        a.put(KEYS.tel(1), b"t")
        a.put(KEYS.cmd_all(), b"c")
        a.put("dat/other-run/est/1", b"no")
        first = await asyncio.wait_for(q.get(), 5)
        second = await asyncio.wait_for(q.get(), 5)
        assert isinstance(first, Received)
        assert [(first.key, first.payload), (second.key, second.payload)] == [
            ("dat/t1/tel/1", b"t"),
            ("dat/t1/cmd/all", b"c"),
        ]
        assert await until(lambda: own == ["dat/t1/tel/1"])
        await asyncio.sleep(0.1)
        assert q.empty()
        sub.close()
        a.put(KEYS.tel(1), b"after close")
        await asyncio.sleep(0.2)
        assert q.empty()

    run(body())


@pytest.mark.timeout(30)
def test_liveliness_appear_and_disappear(make: Factory) -> None:
    a, b = make(), make()

    async def body() -> None:
        events: list[tuple[str, bool]] = []
        first = a.declare_token(KEYS.alive_agent(1))  # alive before the watch: the snapshot
        b.watch_liveliness(KEYS.alive_all(), lambda k, alive: events.append((k, alive)))
        assert await until(lambda: (KEYS.alive_agent(1), True) in events)
        second = a.declare_token(KEYS.alive_injector())
        assert await until(lambda: (KEYS.alive_injector(), True) in events)
        # A liveliness query from a fresh session can come back empty for ~0.2 s although
        # the watcher already saw the tokens (zenoh routes it before it knows their owners).
        both = {KEYS.alive_agent(1), KEYS.alive_injector()}
        assert await until(lambda: b.alive_now(KEYS.alive_all()) == both)
        second.close()
        second.close()  # idempotent
        assert await until(lambda: (KEYS.alive_injector(), False) in events)
        assert first.alive
        t0 = time.monotonic()
        a.close()  # the session goes: its remaining token goes with it
        assert await until(lambda: (KEYS.alive_agent(1), False) in events, 5.0)
        assert time.monotonic() - t0 < 2.0
        assert not first.alive
        assert b.alive_now(KEYS.alive_all(), timeout=0.5) == set()

    run(body())


@pytest.mark.timeout(30)
def test_close_is_idempotent_and_final(make: Factory) -> None:
    a = make()

    async def body() -> None:
        async with a as t:
            t.put(KEYS.est(1), b"x")
            t.subscribe(KEYS.est_all(), lambda *_: None)
        assert a.closed
        a.close()
        await a.aclose()
        with pytest.raises(RuntimeFailure):
            a.put(KEYS.est(2), b"x")
        with pytest.raises(RuntimeFailure):
            a.subscribe(KEYS.est_all(), lambda *_: None)
        with pytest.raises(RuntimeFailure):
            a.declare_token(KEYS.alive_agent(1))

    run(body())
    b = make()
    with b:
        pass
    assert b.closed


@pytest.mark.timeout(30)
def test_subscribe_needs_a_loop_and_keeps_it(make: Factory) -> None:
    a = make()
    with pytest.raises(RuntimeFailure, match="asyncio loop"):
        a.subscribe(KEYS.est_all(), lambda *_: None)

    async def sub() -> None:
        a.subscribe(KEYS.est_all(), lambda *_: None)

    run(sub())
    with pytest.raises(RuntimeFailure, match="another event loop"):
        run(sub())


@pytest.mark.timeout(30)
def test_a_failing_handler_does_not_stop_delivery(make: Factory) -> None:
    a, b = make(), make()

    async def body() -> None:
        got: list[bytes] = []

        def h(_k: str, p: bytes, _kind: str) -> None:
            got.append(p)
            if p == b"boom":
                raise ValueError("handler bug")

        b.subscribe(KEYS.est(1), h)
        await handshake(a, KEYS.est(1), got)
        a.put(KEYS.est(1), b"boom")
        a.put(KEYS.est(1), b"next")
        assert await until(lambda: got == [b"boom", b"next"])

    run(body())


# --- bridge ----------------------------------------------------------------------------------
class CountingLoop:
    """Proxy of a loop that counts cross-thread wake-ups."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.wakeups = 0

    def call_soon_threadsafe(self, cb: Callable[[], None]) -> None:
        self.wakeups += 1
        self.loop.call_soon_threadsafe(cb)

    def call_soon(self, cb: Callable[[], None]) -> None:
        self.loop.call_soon(cb)


@pytest.mark.timeout(30)
def test_bridge_wakes_the_loop_once_per_burst() -> None:
    async def body() -> None:
        proxy = CountingLoop(asyncio.get_running_loop())
        bridge = LoopBridge(proxy)  # type: ignore[arg-type]
        got: list[bytes] = []
        sub = Subscription("k", lambda _k, p, _kind: got.append(p))
        n = 5000

        def producer() -> None:
            for i in range(n):
                bridge.push(sub, "k", i.to_bytes(2, "big"), "put")

        th = threading.Thread(target=producer)
        th.start()
        await asyncio.to_thread(th.join, 10)
        assert await until(lambda: len(got) == n)
        assert [int.from_bytes(p, "big") for p in got] == list(range(n))
        assert proxy.wakeups < n / 10, proxy.wakeups
        sub.active = False
        bridge.push(sub, "k", b"late", "put")
        await asyncio.sleep(0.05)
        assert len(got) == n and bridge.delivered == n

    run(body())


# --- processes that die or freeze -----------------------------------------------------------------
CHILD = """
import sys, time
sys.path.insert(0, {root!r})
from dat_mesh.net.transport import ZenohTransport
from dat_mesh.net.zconf import agent_config
t = ZenohTransport.open(agent_config({endpoint!r}, {mode!r}))
try:
    t.declare_token({key!r})
    print("ready", flush=True)
    time.sleep(30)
finally:
    t.close()
"""


def _spawn_token_holder(endpoint: str, mode: str, key: str) -> subprocess.Popen[str]:
    code = CHILD.format(root=str(ROOT), endpoint=endpoint, mode=mode, key=key)
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)


def _reap(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        try:
            os.kill(proc.pid, signal.SIGCONT)
        except ProcessLookupError:
            pass
        proc.kill()
    proc.wait(10)
    if proc.stdout is not None:
        proc.stdout.close()


async def _watch_child_token(router: RouterHandle, mode: str, sig: signal.Signals) -> float:
    """Seconds from ``sig`` to the DELETE of the child's token at a watcher."""
    key = KEYS.alive_agent(7)
    events: list[tuple[str, bool, float]] = []
    watcher = ZenohTransport.open(agent_config(router.endpoint, mode))  # type: ignore[arg-type]
    proc = _spawn_token_holder(router.endpoint, mode, key)
    try:
        watcher.watch_liveliness(
            KEYS.alive_agents(), lambda k, alive: events.append((k, alive, time.monotonic()))
        )
        assert await until(lambda: any(e[:2] == (key, True) for e in events), 15.0), (
            f"child token never seen; child exit code {proc.poll()}"
        )
        t_sig = time.monotonic()
        os.kill(proc.pid, sig)
        assert await until(lambda: any(e[:2] == (key, False) for e in events), 8.0)
        gone = next(e[2] for e in events if e[:2] == (key, False))
        return gone - t_sig
    finally:
        _reap(proc)
        watcher.close()


@pytest.mark.realtime
@pytest.mark.network
@pytest.mark.timeout(30)
@pytest.mark.parametrize("mode", ["peer", "client"])
def test_sigkilled_process_token_disappears(router: RouterHandle, mode: str) -> None:
    dt = run(_watch_child_token(router, mode, signal.SIGKILL), 25.0)
    assert dt < 3.0, f"token outlived its SIGKILLed process by {dt:.2f} s"


@pytest.mark.realtime
@pytest.mark.network
@pytest.mark.timeout(30)
def test_frozen_process_token_expires_with_the_lease(router: RouterHandle) -> None:
    # SIGSTOP keeps the socket open: only the 1000 ms lease can tell the process is gone
    dt = run(_watch_child_token(router, "peer", signal.SIGSTOP), 25.0)
    assert dt < 3.0, f"frozen process's token lasted {dt:.2f} s; the lease is 1 s"


@pytest.mark.network
@pytest.mark.timeout(30)
def test_peers_mesh_directly_through_router_gossip(router: RouterHandle) -> None:
    # With gossip off on the router (as in some sample configs) peers neither mesh nor get
    # each other's samples: the router does not forward between two peers.
    a = ZenohTransport.open(agent_config(router.endpoint, "peer"))
    b = ZenohTransport.open(agent_config(router.endpoint, "peer"))
    try:

        async def body() -> None:
            assert await until(lambda: b.info()["zid"] in a.info()["peers"], 10.0)
            assert a.info()["routers"] == b.info()["routers"] != []

        run(body())
    finally:
        a.close()
        b.close()


# --- router and configs ------------------------------------------------------------------------------
@pytest.mark.timeout(30)
def test_router_on_a_taken_port_fails_clearly(router: RouterHandle) -> None:
    with pytest.raises(RuntimeFailure, match=str(router.port)):
        open_router(router.port)
    assert router.endpoint == f"tcp/127.0.0.1:{router.port}"
    router.close()
    router.close()
    assert router.closed


def _get(config: Any, key: str) -> Any:
    return json.loads(config.get_json(key))


def test_agent_and_router_configs() -> None:
    port = free_port()
    assert 0 < port < 65536
    r = router_config(port)
    assert _get(r, "mode") == "router"
    assert _get(r, "listen/endpoints") == [f"tcp/127.0.0.1:{port}"]
    assert _get(r, "scouting/multicast/enabled") is False
    for mode in ("peer", "client"):
        c = agent_config(f"tcp/127.0.0.1:{port}", mode)  # type: ignore[arg-type]
        assert _get(c, "mode") == mode
        assert _get(c, "connect/endpoints") == [f"tcp/127.0.0.1:{port}"]
        assert _get(c, "transport/link/tx/lease") == 1000
        assert _get(c, "transport/link/tx/keep_alive") == 4
        assert _get(c, "scouting/multicast/enabled") is False
    assert _get(agent_config("tcp/127.0.0.1:1", "peer"), "listen/endpoints") == ["tcp/127.0.0.1:0"]
    with pytest.raises(ScenarioError, match="mode"):
        agent_config("tcp/127.0.0.1:1", "router")  # type: ignore[arg-type]
    with pytest.raises(ScenarioError, match="endpoint"):
        agent_config("127.0.0.1:7447")
    with pytest.raises(ScenarioError, match="lease"):
        agent_config("tcp/127.0.0.1:1", lease_ms=0)


def test_load_override_keeps_the_users_settings_under_ours(tmp_path: Path) -> None:
    f = tmp_path / "zenoh.json5"
    f.write_text(
        """{
          // a user's file: JSON5, comments allowed
          mode: "client",
          transport: { link: { tx: { queue: { congestion_control: {
              block: { wait_before_close: 1234567 } } } } } },
        }"""
    )
    c = agent_config("tcp/127.0.0.1:7447", "peer", override=f)
    assert _get(c, "mode") == "peer"  # ours win
    assert _get(c, "transport/link/tx/lease") == 1000
    # the user's key survives next to ours (leaf inserts, not subtree replacement)
    assert _get(c, "transport/link/tx/queue/congestion_control/block/wait_before_close") == (1234567)
    plain = load_override(f)
    assert _get(plain, "mode") == "client"
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(ScenarioError, match="bad.json5"):
        load_override(bad)
    with pytest.raises(ScenarioError, match="missing.json5"):
        load_override(tmp_path / "missing.json5")


@pytest.mark.network
@pytest.mark.timeout(60)
def test_hop_latency_measurement_runs() -> None:
    from dat_mesh.cli.netbench import measure_hop_latency

    r = measure_hop_latency("peer", rate_hz=200.0, duration_s=0.5, warmup_s=0.1, timeout_s=45)
    assert r["sent"] > 0 and r["received"] == r["sent"]
    assert 0 < r["p50_ms"] <= r["p99_ms"]


@pytest.mark.network
@pytest.mark.timeout(90)
@pytest.mark.parametrize("raw", [True, False])
def test_bare_lockstep_floor_completes_every_round(raw: bool) -> None:
    """The floor benchmark's processes finish all their rounds on a small graph (each waits
    for its neighbours every round, so a lost or misrouted sample would stall it)."""
    from dat_mesh.cli.netbench import measure_lockstep_floor

    r = measure_lockstep_floor([(1, 2), (2, 3), (1, 3)], "peer", rounds=200, raw=raw,
                               timeout_s=60)
    assert r["rounds"] == 200 and r["wall_s"] > 0 and r["rounds_per_s"] > 0
    assert r["cpu_workers_s"] > 0
