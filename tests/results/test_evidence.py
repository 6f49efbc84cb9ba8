"""The evidence checker in process: a run's segments written by real journals with real
sealed messages (the simulator's trajectory as the agents would have sent it), then tampered
with as an insider would, and judged."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dat_mesh.engine.journal import Journal
from dat_mesh.protocol import identity as ident
from dat_mesh.protocol import segment as seg
from dat_mesh.protocol import wire
from dat_mesh.protocol.auth import RunSecrets
from dat_mesh.protocol.channels import RunChannels
from dat_mesh.protocol.keyexpr import RunKeys
from dat_mesh.results import evidence
from dat_mesh.sim.simulator import Record, simulate
from dat_mesh.spec import metrics
from tests.conftest import scenario

RUN = "ev"
K_ = RunKeys(RUN)
T0 = 1_700_000_000_000_000_000  # ns
H_NS = 1_000_000  # 1 ms a round


@dataclass
class Run:
    """A run's segments as its processes would write them, before they are written."""

    sc: object
    ref: Record
    secrets: RunSecrets
    journals: dict[str, Journal] = field(default_factory=dict)
    chunks: dict[str, list[bytes]] = field(default_factory=dict)

    def ring(self, who: str):
        kr = self.secrets.keyring(ident.on_wire(who))
        kr.declare_puts(RunChannels.of_scenario(self.sc))
        return kr

    def write(self, folder: Path, drop_last: dict[str, int] | None = None) -> Path:
        folder.mkdir(parents=True, exist_ok=True)
        for who, chunks in self.chunks.items():
            keep = chunks[: len(chunks) - (drop_last or {}).get(who, 0)]
            (folder / seg.segment_name(who, 0)).write_bytes(b"".join(keep))
        return folder

    def judge(self, folder: Path):
        phi = evidence.reference_phi(self.sc, self.ref)
        ev = evidence.gather(self.sc, RUN, folder, self.secrets.keyring(ident.SUPERVISOR), phi,
                             T0 / 1e9)
        rec, counts = evidence.record(ev)
        return ev, rec, counts


def make_run(sc, every: int = 100, tamper=None) -> Run:
    """Every agent's estimates sealed as it sends them, taken by its neighbours, its rows; the
    injector-free supervisor's meta, start and stop. ``tamper(run, k)`` may add records after
    round k's."""
    ref = simulate(sc)
    run = Run(sc, ref, RunSecrets.new(RUN))
    n, K = sc.network.agents, sc.n_rounds
    topo = sc.topology()
    names = [ident.agent(a) for a in range(1, n + 1)] + [ident.SUPERVISOR]
    run.journals = {w: Journal(RUN, w, 0) for w in names}
    run.chunks = {w: [] for w in names}
    rings = {w: run.ring(w) for w in names}
    sup = run.journals[ident.SUPERVISOR]
    for key, payload in ((K_.meta("run"), wire.encode(wire.Meta(seq=1, t=0.0, run=RUN, scenario="",
                                                                 start=T0 / 1e9))),
                         (K_.cmd_all(), wire.encode(wire.Command(seq=1, t=0.0, cmd="start")))):
        sup.sent(key, rings[ident.SUPERVISOR].seal(key, payload), T0)
    law = sc.law.kind
    for k in range(K):
        t = T0 + k * H_NS
        for a in range(1, n + 1):
            i = a - 1
            key = K_.est(a)
            sealed = rings[ident.agent(a)].seal(key, wire.encode_estimate(
                a, k, k * sc.run.dt, k + 1, ref.x[k, i].tolist(), 0))
            run.journals[ident.agent(a)].sent(key, sealed, t)
            for j in topo.neighbours(i):
                run.journals[ident.agent(j + 1)].took(key, sealed, t + 1000)
            est = None if ref.est is None else ref.est[k, i]
            xhat = None if law != "aa-dat" or ref.xhat is None else ref.xhat[k, i]
            run.journals[ident.agent(a)].row(t, k, ref.x[k, i], ref.z[k, i], ref.phi[k, i],
                                            ref.u[k, i], ref.d[k, i], est, xhat,
                                            [j + 1 for j in topo.neighbours(i)])
        if tamper is not None:
            tamper(run, k, rings)
        if (k + 1) % every == 0:
            for w, j in run.journals.items():
                c = j.chunk(t)
                if c is not None:
                    run.chunks[w].append(c)
    key = K_.cmd_all()
    sup.sent(key, rings[ident.SUPERVISOR].seal(key, wire.encode(wire.Command(seq=2, t=0.0,
                                                                             cmd="stop"))),
             T0 + K * H_NS)
    for w, j in run.journals.items():
        c = j.close(T0 + K * H_NS + 1)
        if c is not None:
            run.chunks[w].append(c)
    return run


def fig4(d: float = 0.5):
    return scenario("fig4_ad_dat", **{"run.duration": d})


def verdict(sc, rec: Record) -> dict:
    return metrics.judge(sc, rec.t, rec.error(), rec.live, rec.components)


# ------------------------------------------------------------------------- clean runs
def test_a_clean_record_is_the_simulators_to_the_bit(tmp_path):
    sc = fig4()
    run = make_run(sc)
    ev, rec, counts = run.judge(run.write(tmp_path / "segments"))
    assert np.array_equal(rec.x, run.ref.x) and np.array_equal(rec.z, run.ref.z)
    assert rec.running.all() and rec.live.all()
    assert ev.findings == {} and evidence.verdict_reasons(ev) == []
    assert verdict(sc, rec) == verdict(sc, run.ref)
    assert all(c["sent"] == sc.n_rounds for c in counts.values())
    assert all(i.clean_end and not i.missing for i in ev.segments.values())


# ------------------------------------------------------------------------- claims
def test_forged_rows_are_named_and_change_nothing(tmp_path):
    """Agent 3's record claims phi + 1 in the tail (what an insider forging telemetry did):
    the rows are named as contradicting the evidence, its claims are not used, and x, the
    centroid and the verdict are the evidence's, the simulator's."""
    sc = fig4()
    K = sc.n_rounds

    def forge(run, k, rings):
        if k >= K - 100:
            j = run.journals["agent-3"]
            row = next(r for r in reversed(j.recs) if r[0] == seg.ROW and r[2] == k)
            row[5] = [v + 1.0 for v in row[5]]

    run = make_run(sc, tamper=forge)
    ev, rec, _ = run.judge(run.write(tmp_path / "segments"))
    (f,) = ev.findings.values()
    assert (f.sender, f.reason, f.count) == ("agent-3", "claim", 100)
    assert "phi" in f.detail and 3 in ev.untrusted_claims
    assert np.array_equal(rec.x, run.ref.x)
    assert np.isnan(rec.z[:, 2]).all()  # agent 3's own account is not used
    assert verdict(sc, rec)["tail_max_error"] == verdict(sc, run.ref)["tail_max_error"]


@pytest.mark.parametrize("own", [False, True])
def test_a_status_that_frames_others_names_its_writer_only(tmp_path, own):
    """A status sealed with agent 3's keys: "stopped by command", and agents 1 and 4 accused
    of equivocation. Sent by someone holding agent 3's identity (its process never sent it):
    a forgery, naming agent 3. Sent by agent 3's own process (a compromised or buggy agent):
    each false claim names agent 3. Never the accused."""
    sc = fig4()

    def forge(run, k, rings):
        if k == 200:
            key = K_.status(3)
            st_ = wire.encode(wire.Status(sender=3, seq=99, t=0.2, state="stopped", rounds=200,
                                          halt="command", halt_round=200, equivocators=[1, 4]))
            sealed = rings["agent-3"].seal(key, st_)
            if own:
                run.journals["agent-3"].sent(key, sealed, T0 + k * H_NS - 100)
            run.journals[ident.SUPERVISOR].took(key, sealed, T0 + k * H_NS)

    run = make_run(sc, tamper=forge)
    ev, rec, _ = run.judge(run.write(tmp_path / "segments"))
    found = {(f.sender, f.reason) for f in ev.findings.values()}
    if own:
        assert found == {("agent-3", "false-stop"), ("agent-3", "false-accusation")}
        details = " | ".join(f.detail for f in ev.findings.values())
        assert "stopped by command" in details and "accuses agents [1, 4]" in details
    else:
        assert found == {("agent-3", "forged")}
    assert np.array_equal(rec.x, run.ref.x)


def test_a_halt_stamped_just_before_the_stop_record_is_no_false_stop(tmp_path):
    """On Ctrl-C the supervisor sends stop; an agent on the other core halts and stamps its
    status before the supervisor's own record of the put (measured: agents 2 and 4 of an
    interrupted run, named false-stop). Two processes' stamps of one exchange: not a claim."""
    sc = fig4()
    K = sc.n_rounds

    def halt(run, k, rings):
        if k == K - 1:
            key = K_.status(3)
            st_ = wire.encode(wire.Status(sender=3, seq=99, t=k * sc.run.dt, state="stopped",
                                          rounds=K, halt="command", halt_round=K - 1))
            sealed = rings["agent-3"].seal(key, st_)
            # the stop is recorded at T0 + K h: this status 2 ms before it
            run.journals["agent-3"].sent(key, sealed, T0 + K * H_NS - 2_000_000)
            run.journals[ident.SUPERVISOR].took(key, sealed, T0 + K * H_NS - 1_000_000)

    run = make_run(sc, tamper=halt)
    ev, rec, _ = run.judge(run.write(tmp_path / "segments"))
    assert ev.findings == {}
    assert np.array_equal(rec.x, run.ref.x)


# ------------------------------------------------------------------------- evidence
def forge_round_150(sc, stale: bool):
    """A tamper: the insider seals another x for agent 3's round 150 with a seq above the
    genuine one, and agent 1 takes it first (``stale``: and refuses the genuine one as stale,
    as a receiver's guard does)."""

    def forge(run, k, rings):
        if k == 150:
            key = K_.est(3)
            forged = rings["agent-3"].seal(key, wire.encode_estimate(
                3, k, k * sc.run.dt, 10_000, (run.ref.x[k, 2] + 0.5).tolist(), 0))
            j1 = run.journals["agent-1"]
            genuine = next(r for r in reversed(j1.recs) if r[0] == seg.TOOK and r[2] == key)
            j1.recs.remove(genuine)
            j1.took(key, forged, genuine[1] - 10)
            if stale:
                j1.dropped(key, "stale", genuine[3], genuine[1])

    return forge


def test_equivocation_with_a_higher_seq_is_named_whatever_the_stale_copy(tmp_path):
    """Two sealed values for one round (:func:`forge_round_150`): equivocation, naming
    agent 3, applied."""
    sc = fig4()
    run = make_run(sc, tamper=forge_round_150(sc, stale=True))
    ev, rec, _ = run.judge(run.write(tmp_path / "segments"))
    eq = [f for f in ev.findings.values() if f.reason == "equivocation"]
    assert len(eq) == 1 and eq[0].sender == "agent-3" and eq[0].applied
    assert "agent-1" in eq[0].receivers
    assert any(r.startswith("agent-3 sent two different estimates") for r in
               evidence.verdict_reasons(ev))
    assert np.array_equal(rec.x, run.ref.x)  # the record holds what agent 3's process sent


def test_equivocation_beyond_the_findings_bound_is_still_named(tmp_path, monkeypatch):
    """Past MAX_ITEMS kinds of findings (a hostile run fills them) an equivocation is counted
    under its sender's catch-all finding, with its receivers; judging does not crash."""
    sc = fig4()
    monkeypatch.setattr(evidence, "MAX_ITEMS", 0)  # every kind already taken
    run = make_run(sc, tamper=forge_round_150(sc, stale=False))
    ev, _, _ = run.judge(run.write(tmp_path / "segments"))
    eq = [f for f in ev.findings.values() if f.reason == "equivocation"]
    assert len(eq) == 1 and eq[0].sender == "agent-3" and eq[0].key == "*"
    assert "agent-1" in eq[0].receivers and eq[0].applied


def test_a_killed_agents_lost_chunk_is_named_and_its_rounds_come_from_its_neighbours(tmp_path):
    """Agent 5's last two chunks never reached its file (SIGKILL): its segment has no final
    chunk; the rounds it ran meanwhile are in its neighbours' records of what they took."""
    sc = fig4()
    run = make_run(sc)
    ev, rec, counts = run.judge(run.write(tmp_path / "segments", drop_last={"agent-5": 2}))
    info = ev.segments[("agent-5", 0)]
    assert not info.clean_end and info.last_round is not None
    assert np.array_equal(rec.x, run.ref.x) and rec.running.all()
    assert counts["5"]["taken"] > 0 and counts["5"]["sent"] + counts["5"]["taken"] == sc.n_rounds
    fields = evidence.summary_fields(ev, counts)
    (cut,) = fields["evidence"]["incomplete_segments"]
    assert cut["identity"] == "agent-5" and "killed" in cut["why"]
    assert ev.findings == {}  # a lost chunk is no intrusion


def test_a_killed_agents_last_messages_are_no_forgery_beside_its_rejoin(tmp_path):
    """Agent 5 killed: its last two chunks (0.1 s of rounds) never reached its file, and the
    process of its rejoin, started before its event, has a record from 50 ms after the cut.
    What the neighbours took from the killed incarnation meanwhile is the killed one's, lost
    with it: no forgery (a crash drill with its rejoin 3 s after it once failed on this). A
    message sealed as that incarnation long after it died, inside the new one's record, is."""
    sc = fig4(1.0)
    run = make_run(sc)
    folder = run.write(tmp_path / "segments", drop_last={"agent-5": 2})
    cut_t = T0 + 899 * H_NS + 1000  # its last record in the chunks it wrote (round 899 taken)
    j = Journal(RUN, "agent-5", 1)
    j.event("started", cut_t + 50 * H_NS)
    j.event("token", cut_t + 900 * H_NS, up=True)
    (folder / seg.segment_name("agent-5", 1)).write_bytes(j.close(cut_t + 900 * H_NS))
    # 0.7 s after the cut (past what a kill loses, evidence.LOST_WITH_A_KILL), agent 4 refuses
    # an estimate sealed as the dead incarnation's
    key = K_.est(5)
    ghost = run.ring("agent-5").seal(key, wire.encode_estimate(5, 100, 0.1, 999_998, [0.0], 0))
    j4 = Journal(RUN, "agent-4", 0)
    j4.seq = len(run.chunks["agent-4"])
    j4.dropped(key, "window", ghost, cut_t + 700 * H_NS)
    with (folder / seg.segment_name("agent-4", 0)).open("ab") as f:
        f.write(j4.chunk(cut_t + 700 * H_NS))
    ev, rec, _ = run.judge(folder)
    assert not ev.segments[("agent-5", 0)].clean_end and ev.segments[("agent-5", 0)].t1 == cut_t
    forged = [f for f in ev.findings.values() if f.reason == "forged"]
    assert [(f.sender, f.count, f.applied) for f in forged] == [("agent-5", 1, False)], forged
    assert np.array_equal(rec.x, run.ref.x)


def test_a_flood_of_sealed_copies_is_named_by_its_sender(tmp_path):
    sc = fig4()

    def flood(run, k, rings):
        if k == 300:
            key = K_.est(3)
            sealed = rings["agent-3"].seal(key, wire.encode_estimate(
                3, k, k * sc.run.dt, k + 1, run.ref.x[k, 2].tolist(), 0))
            j4 = run.journals["agent-4"]
            for m in range(5000):
                j4.dropped(key, "duplicate", sealed, T0 + k * H_NS + m)

    run = make_run(sc, tamper=flood)
    ev, _, _ = run.judge(run.write(tmp_path / "segments"))
    fl = [f for f in ev.findings.values() if f.reason == "flood"]
    assert len(fl) == 1 and fl[0].sender == "agent-3" and "agent-4" in fl[0].receivers


def test_a_sealed_estimate_its_sender_never_sent_is_a_forgery(tmp_path):
    """Far-future rounds sealed with agent 3's keys, refused by agent 1 (window): agent 3's
    own record, which runs on past them, never sent them."""
    sc = fig4()

    def forge(run, k, rings):
        if k == 100:
            key = K_.est(3)
            sealed = rings["agent-3"].seal(key, wire.encode_estimate(
                3, 400, 0.4, 999_999, [0.0], 0))
            run.journals["agent-1"].dropped(key, "window", sealed, T0 + k * H_NS)

    run = make_run(sc, tamper=forge)
    ev, rec, _ = run.judge(run.write(tmp_path / "segments"))
    found = {(f.sender, f.reason) for f in ev.findings.values()}
    assert ("agent-3", "forged") in found and ("agent-3", "equivocation") in found
    assert np.array_equal(rec.x, run.ref.x)


def test_a_tampered_segment_file_loses_its_tail_only(tmp_path):
    sc = fig4()
    run = make_run(sc)
    folder = run.write(tmp_path / "segments")
    p = folder / seg.segment_name("agent-2", 0)
    data = bytearray(p.read_bytes())
    data[-20] ^= 0xFF  # damage in the last chunk
    p.write_bytes(bytes(data))
    ev, rec, _ = run.judge(folder)
    info = ev.segments[("agent-2", 0)]
    assert info.damage is not None and "checksum" in info.damage
    assert np.array_equal(rec.x, run.ref.x)  # agent 2's last rounds are in 1's and 4's records


# ------------------------------------------------------------------------- fuzz
_FIELDS = {"x": 3, "z": 4, "phi": 5}


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(agent=st.integers(1, 6), k=st.integers(0, 199), which=st.sampled_from(sorted(_FIELDS)),
       delta=st.floats(1e-9, 1e6, allow_nan=False) | st.floats(-1e6, -1e-9, allow_nan=False))
def test_fuzz_any_forged_row_is_named_and_never_moves_the_record(tmp_path_factory, agent, k, which,
                                                                  delta):
    sc = fig4(0.2)

    def forge(run, kk, rings):
        if kk == k:
            j = run.journals[ident.agent(agent)]
            row = next(r for r in reversed(j.recs) if r[0] == seg.ROW and r[2] == k)
            row[_FIELDS[which]] = [v + delta for v in row[_FIELDS[which]]]

    run = make_run(sc, every=50, tamper=forge)
    ev, rec, _ = run.judge(run.write(tmp_path_factory.mktemp("s") / "segments"))
    named = [f for f in ev.findings.values() if f.reason == "claim"]
    assert [f.sender for f in named] == [ident.agent(agent)]
    assert np.array_equal(rec.x, run.ref.x)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(halt=st.sampled_from(["command", None]), accused=st.lists(st.integers(1, 6), max_size=4),
       rounds=st.integers(0, 199))
def test_fuzz_forged_statuses_frame_nobody(tmp_path_factory, halt, accused, rounds):
    """Whatever a forged status of agent 3 says, the evidence names agent 3 only (a forgery,
    and each false claim), never the accused."""
    sc = fig4(0.2)

    def forge(run, k, rings):
        if k == 50:
            key = K_.status(3)
            st_ = wire.encode(wire.Status(sender=3, seq=77, t=0.05, state="running",
                                          rounds=rounds, halt=halt,
                                          halt_round=rounds if halt else None,
                                          equivocators=sorted(set(accused))))
            run.journals[ident.SUPERVISOR].took(key, rings["agent-3"].seal(key, st_),
                                                T0 + k * H_NS)

    run = make_run(sc, every=50, tamper=forge)
    ev, rec, _ = run.judge(run.write(tmp_path_factory.mktemp("s") / "segments"))
    assert {f.sender for f in ev.findings.values()} == {"agent-3"}
    assert np.array_equal(rec.x, run.ref.x)


def test_aa_dat_records_equal_the_simulator(tmp_path):
    sc = scenario("fig8_aa_dat", **{"run.duration": 0.4})
    run = make_run(sc)
    ev, rec, _ = run.judge(run.write(tmp_path / "segments"))
    assert np.array_equal(rec.x, run.ref.x) and ev.findings == {}


@pytest.mark.parametrize("burst", [0, 10_000])
def test_hosts_in_lock_step_faster_than_the_flood_floor_are_no_flood(tmp_path, burst):
    """Two hosts at 2,000 rounds a second each send one block a round to the other: twice the
    floor, but within their own round rate. A burst of copies beyond it is a flood."""
    sc = scenario("fig4_ad_dat", **{"run.duration": 0.5, "run.hosts": 2})
    secrets = RunSecrets.new(RUN)
    names = [ident.host(0), ident.host(1)]
    rings = {w: secrets.keyring(w) for w in names}
    for kr in rings.values():
        kr.declare_puts(RunChannels.of_scenario(sc))
    journals = {w: Journal(RUN, w, 0) for w in names}
    rows = np.zeros((3, 1))
    for k in range(2000):  # one second at 0.5 ms a round
        t = T0 + k * 500_000
        for h, other in ((0, 1), (1, 0)):
            key = K_.blk(h, other)
            sealed = rings[ident.host(h)].seal(key, wire.encode_block(h, other, k, k + 1, rows))
            journals[ident.host(h)].sent(key, sealed, t)
            journals[ident.host(other)].took(key, sealed, t + 1000)
            if h == 0 and k == 1000:
                for m in range(burst):
                    journals[ident.host(1)].dropped(key, "duplicate", sealed, t + 2000 + m)
    folder = tmp_path / "segments"
    folder.mkdir()
    for w, j in journals.items():
        (folder / seg.segment_name(w, 0)).write_bytes(j.close(T0 + 2000 * 500_000))
    ev = evidence.gather(sc, RUN, folder, secrets.keyring(ident.SUPERVISOR),
                         np.zeros((sc.n_rounds, 6, 1)), T0 / 1e9)
    floods = {(f.sender, tuple(sorted(f.receivers))) for f in ev.findings.values()
              if f.reason == "flood"}
    assert floods == ({("host-0", ("host-1",))} if burst else set())
