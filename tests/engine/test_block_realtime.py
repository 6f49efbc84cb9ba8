"""The real-time block core (:mod:`dat_mesh.engine.block_realtime`) driven by hand: two hosts
of Fig. 4 (agents 1-3 and 4-6), virtual clock, block messages handed over directly."""

from __future__ import annotations

import numpy as np
import pytest

from dat_mesh.engine import block as blk
from dat_mesh.engine.block_realtime import RealtimeBlockCore
from dat_mesh.engine.lockstep import Done
from dat_mesh.spec.scenario import load_scenario, with_overrides


def _pair(compensate: bool = True):
    sc = with_overrides(load_scenario("scenarios/fig4_ad_dat.toml"), **{
        "run.clock": "real-time", "run.duration": 0.02, "run.hosts": 2,
        "law.switch": "tanh", "law.width": 0.5, "run.compensate": compensate})
    blocks = sc.host_blocks()
    cores = [RealtimeBlockCore(sc, h, blocks, blk.initial_block_state(sc, np.asarray(ids) - 1))
             for h, ids in enumerate(blocks)]
    for c in cores:
        for j in c.ghosts:
            c.on_token(int(j), True, 0.0)
        c.start(0.0)
    return sc, cores


def _poll(core, t):
    """Poll; the block messages it publishes (as the receiver decodes them) and its steps."""
    msgs, steps = [], []
    for act in core.poll(t):
        if isinstance(act, blk.PublishBlock):
            msgs.append(blk.BlockMsg(core.host, act.to, act.k, 0, 0, act.x.copy()))
        elif isinstance(act, blk.BlockStep):
            steps.append(act)
    return msgs, steps


def _seq(msgs):
    for i, m in enumerate(msgs):  # the sender's sequence, as the wire carries it
        yield blk.BlockMsg(m.sender, m.to, m.k, m.k + 1 + i, 0, m.x)


def _round0(a, b):
    """Round 0's blocks exchanged and round 0 computed at the epoch by both hosts; host 1's
    blocks of round 1 (held back from host 0 by the caller)."""
    ma, _ = _poll(a, 0.0)
    mb, _ = _poll(b, 0.0)
    for m in _seq(mb):
        a.on_block(m)
    for m in _seq(ma):
        b.on_block(m)
    _poll(a, 0.0)
    mb1, _ = _poll(b, 0.0)
    return mb1


def test_nothing_is_computed_before_its_round_is_due():
    sc, (a, b) = _pair()
    h = sc.run.dt
    ma, _ = _poll(a, 0.0)
    mb, _ = _poll(b, 0.0)
    for m in _seq(mb):
        assert a.on_block(m)
    _, steps = _poll(a, 0.0)
    assert [s.k for s in steps] == [0]  # round 0 is due at the epoch
    _, steps = _poll(a, 0.5 * h)
    assert steps == [] and a.k == 1 and a.deadline == pytest.approx(h)


def test_a_late_block_is_held_then_paired_so_both_ends_apply_opposite_terms():
    """Round 1 of host 0 goes on at its receive deadline without host 1's block (its ghost
    rows hold host 1's x of round 0); when the block comes, what host 0's rows should have
    received at round 1 from those edges, less what they did, is owed to them and paid into
    the coupling of the next round."""
    sc, (a, b) = _pair()
    h = sc.run.dt
    mb1 = _round0(a, b)
    x_held = a.x_all[a.recv_rows[1]].copy()  # host 1's x of round 0
    _, steps = _poll(a, h)  # round 1 due: host 1's block is not in, it waits
    assert steps == [] and a.waiting and a.deadline == pytest.approx(1.5 * h)
    _, steps = _poll(a, 1.5 * h)  # the receive deadline: on without it
    assert [s.k for s in steps] == [1] and a.rt["deadline"] == 1
    late = next(_seq(mb1))
    assert late.k == 1
    assert a.on_block(late) and a.rt["late"] == 1 and a.rt["paired"] == 1
    # the owed coupling, computed here from the graph: edge (i, j), i < j, adds
    # tanh((x_i - x_j) / width) at i and subtracts it at j, so an own row gets
    # tanh((x_own - x_ghost) / width) at either end (tanh is odd)
    x1 = a.history[1]
    width = sc.law.width
    want = np.zeros_like(a.debt)
    for i, j in sc.topology().edges:
        for own, ghost in ((int(i), int(j)), (int(j), int(i))):
            if 0 <= a.local[own] < a.m and a.local[ghost] >= a.m:
                r, g = int(a.local[own]), int(np.flatnonzero(a.recv_ids[1] == ghost)[0])
                want[r] += (np.tanh((x1[r] - late.x[g]) / width)
                            - np.tanh((x1[r] - x_held[g]) / width))
    assert np.abs(a.debt).max() > 0
    np.testing.assert_allclose(a.debt, want, rtol=0, atol=1e-12)
    # paid at the next round (within DEBT_MAX a round), and the ghost rows now hold round 1
    np.testing.assert_array_equal(a.x_all[a.recv_rows[1]], late.x)
    _poll(a, 2 * h)
    _poll(a, 2.5 * h)  # round 2 goes on at its deadline too (host 1 sent no more)
    assert not a.debt.any()


def test_without_compensation_a_late_block_is_held_and_not_paired():
    sc, (a, b) = _pair(compensate=False)
    h = sc.run.dt
    mb1 = _round0(a, b)
    _poll(a, h)
    _poll(a, 1.5 * h)
    assert a.on_block(next(_seq(mb1))) and a.rt["late"] == 1 and a.rt["paired"] == 0
    assert not a.debt.any() and a.used == {}


def test_every_round_computed_and_done_at_the_horizon():
    sc, (a, b) = _pair()
    h, K = sc.run.dt, sc.n_rounds
    t, ends = 0.0, {0: [], 1: []}
    while not (ends[0] and ends[1]) and t < 2 * K * h:
        out = {}
        for c in (a, b):
            acts = c.poll(t)
            ends[c.host] += [x for x in acts if isinstance(x, Done)]
            out[c.host] = [blk.BlockMsg(c.host, x.to, x.k, 0, 0, x.x.copy()) for x in acts
                           if isinstance(x, blk.PublishBlock)]
        for m in _seq(out[1]):
            a.on_block(m)
        for m in _seq(out[0]):
            b.on_block(m)
        t += 0.25 * h
    assert [d.k for d in ends[0]] == [d.k for d in ends[1]] == [K]
    assert a.rt["ticks"] == b.rt["ticks"] == K and a.rt["deadline"] == 0
    # no round before its time: the last was computed at its due time, K - 1 ticks in
    assert t - 0.25 * h >= (K - 1) * h
