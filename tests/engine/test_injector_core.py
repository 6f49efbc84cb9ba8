"""The injector process sends what the pacing core decides (the core the simulated world
runs), over the in-memory transport twin: no processes, real messages."""

from __future__ import annotations

import asyncio

import numpy as np

from dat_mesh.engine.pacing import RESEND, WINDOW, PacingCore, next_period, rt_span
from dat_mesh.net.transport import MemoryBus, MemoryTransport
from dat_mesh.procs.injector import Injector, InjectorConfig
from dat_mesh.protocol import wire
from dat_mesh.protocol.keyexpr import RunKeys
from dat_mesh.spec import injection
from tests.conftest import scenario

RUN = "inj"
K = RunKeys(RUN)


def _tel(agent: int, k0: int, k1: int) -> bytes:
    rows = [wire.TelemetryRow.model_construct(k=k, t=k * 0.001, z=[0.0], x=[0.0], phi=[0.0],
                                              u=[0.0], d=[0.0], nbrs=[]) for k in range(k0, k1)]
    return wire.encode(wire.Telemetry.model_construct(v=1, sender=agent, seq=1, inc=0, rows=rows))


def _status(agent: int, ctrl_wait: int | None) -> bytes:
    return wire.encode(wire.Status.model_construct(
        v=1, sender=agent, seq=1, t=0.0, inc=0, state="running", rounds=0, drops={}, msgs={},
        lateness={}, detail="", ctrl_wait=ctrl_wait))


def test_the_injector_sends_what_the_pacing_core_decides() -> None:
    sc = scenario("fig4_ad_dat", **{"run.duration": 3.0})
    core = PacingCore(sc)  # fed the same events as the process, for comparison
    expected: list[tuple[int, int]] = []

    async def go() -> list[wire.Control]:
        bus = MemoryBus()
        got: list[wire.Control] = []
        seen = MemoryTransport(bus)
        seen.subscribe(f"dat/{RUN}/ctrl/*", lambda key, p, kind: got.append(
            wire.decode_control(p, key_agent=K.agent_of(key), dim=1)))
        inj = Injector(InjectorConfig(run=RUN, scenario=sc), MemoryTransport(bus))
        for event, sends in (
                (lambda: inj.on_liveliness(K.alive_agent(2), True), lambda: core.on_token(1)),
                (lambda: inj.on_telemetry(K.tel(2), _tel(2, 0, 601), "put"),
                 lambda: core.on_progress(1, 601)),
                (lambda: inj.on_status(K.status(2), _status(2, 5), "put"),
                 lambda: core.resend(1, 5)),
                (lambda: inj.on_status(K.status(2), _status(2, None), "put"), lambda: [])):
            event()
            expected.extend((a + 1, k + j) for a, k, d in sends() for j in range(len(d)))
            for _ in range(50):
                await asyncio.sleep(0)
        seen.close()
        return got

    got = asyncio.run(go())
    # a message holds up to core.span rounds: a window of WINDOW rounds is WINDOW / span messages
    assert core.span == wire.CTRL_SPAN_MAX and max(m.span for m in got) == core.span
    assert len(got) < (WINDOW + 601 + RESEND) / 8
    assert [(m.target, m.k + j) for m in got for j in range(m.span)] == expected
    # the first window at the token, a top-up from the telemetry, RESEND rounds from the wait
    assert [k for _, k in expected[:WINDOW]] == list(range(WINDOW))
    assert [k for _, k in expected[WINDOW:WINDOW + 601]] == list(range(WINDOW, 601 + WINDOW))
    assert len(expected) == WINDOW + 601 + RESEND
    assert [k for _, k in expected[-RESEND:]] == list(range(5, 5 + RESEND))
    # the values are the injection plan's, as the simulator sums them
    plan = injection.resolve(sc)
    ks = np.array([k for _, k in expected])
    want = injection.for_agent(plan, 1, ks * sc.run.dt, 1)
    assert np.array_equal(np.array([v for m in got for v in m.rows(1)]), want)


def test_ad_hoc_targets_and_the_real_time_schedule() -> None:
    sc = scenario("fig4_ad_dat")
    assert PacingCore(sc).targets == list(range(6))  # every agent is a target there
    assert PacingCore(sc, only=[2, 5]).targets == [1, 4]
    got = PacingCore(sc, only=[3]).window(0.2505, 11)  # tick 250 and the ten after it
    assert [(a, k) for a, k, _ in got] == [(2, 250)]
    assert np.array_equal(got[0][2], injection.for_agent(injection.resolve(sc), 2,
                                                         np.arange(250, 261) * sc.run.dt, 1))
    assert rt_span(0.05, 0.005) == 11 and rt_span(0.05, 0.02) == 3  # the period's ticks + 1
    assert rt_span(0.05, 0.001) == 51 and rt_span(0.05, 0.0001) == wire.CTRL_SPAN_MAX
    assert rt_span(0.001, 0.005) == 2
    assert next_period(3, 0.035, 0.01) == 4  # on time: the next one
    assert next_period(3, 0.071, 0.01) == 8  # late: the missed periods are skipped


def test_the_real_time_injector_streams_windows_that_cover_every_tick() -> None:
    """Real time: one message per target per RT_PERIOD holding the values of the period's
    ticks and one more, each the plan's value at its tick's time."""
    import time

    from dat_mesh.engine.pacing import RT_PERIOD

    sc = scenario("fig6_crash_rt")
    h, p = sc.run.dt, sc.signals.dim
    span = rt_span(RT_PERIOD, h)

    async def go() -> list[wire.Control]:
        bus = MemoryBus()
        got: list[wire.Control] = []
        seen = MemoryTransport(bus)
        seen.subscribe(f"dat/{RUN}/ctrl/*", lambda key, pl, kind: got.append(
            wire.decode_control(pl, key_agent=K.agent_of(key), dim=p)))
        inj = Injector(InjectorConfig(run=RUN, scenario=sc), MemoryTransport(bus))
        inj.epoch = time.time()
        inj.started.set()
        task = asyncio.ensure_future(inj.stream())
        for _ in range(400):  # bounded: until three windows per target arrived
            await asyncio.sleep(0.01)
            if len(got) >= 3 * len(inj.targets):
                break
        inj.stop.set()
        task.cancel()
        seen.close()
        return got

    got = asyncio.run(go())
    plan = injection.resolve(sc)
    by_target: dict[int, list[wire.Control]] = {}
    for m in got:
        by_target.setdefault(m.target, []).append(m)
        assert m.span == span and m.t == m.k * h
        want = injection.for_agent(plan, m.target - 1, np.arange(m.k, m.k + span) * h, p)
        assert np.array_equal(np.array(m.rows(p)), want)
    assert by_target, "no window arrived"
    for ms in by_target.values():
        assert len(ms) >= 2
        # on time, each window starts within the one before (a loop late by more than a
        # tick leaves a gap, where the agent keeps the window's last value: not asserted)
        assert all(a.k < b.k for a, b in zip(ms, ms[1:], strict=False))
