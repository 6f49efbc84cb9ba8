"""Verdicts from evidence: a run's segments read, checked, and made into its record.

Every process of a run kept a segment of what it sent, took and refused
(:mod:`dat_mesh.protocol.segment`). Here the supervisor, which holds the run's master secret
and its reference implementation (the scenario's laws, references and membership), reads them
all and separates what it can verify from what processes say about themselves:

- **evidence**: a sealed message recorded by anyone (its sender as sent, a receiver as taken
  or refused) whose notary tag, the supervisor's, checks out. Only the sender's identity can
  make that tag, so the message is the sender's whoever recorded it. The trajectory x comes
  from the estimates (as sent, and as the neighbours took them), phi and the centroid from the
  scenario, membership from the schedule and from who was running;
- **claims**: a process's rows (its account of z, u, d, the observers, whom it coupled) and its
  statuses (halts, counters, accusations). A claim is checked against the evidence (its x
  against its sealed estimate, its phi against the scenario's, x = z + phi, a halt "by command"
  against the commands the supervisor sent, an accusation of equivocation against the record)
  and used only where it agrees; one that does not names its writer.

What the evidence shows is named, each with its sender: two different sealed values for one
round (equivocation, whatever their sequence numbers), a claim contradicting the evidence, a
sender over its rate (a flood), hostile messages the receivers refused (forged, replayed,
oversize, beyond the control bound...). Where an intrusion changed what an agent computed, the
verdict says so. Missing chunks (a process killed while writing) are named with the rounds
they covered; the rounds they held come from the other processes' records where there are any.
"""

from __future__ import annotations

import gc
import math
from collections import Counter, defaultdict
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dat_mesh.engine.journal import FLUSH_EVERY
from dat_mesh.errors import WireError
from dat_mesh.protocol import identity as ident
from dat_mesh.protocol import segment as seg
from dat_mesh.protocol import wire
from dat_mesh.protocol.auth import Keyring
from dat_mesh.protocol.blocks import block_round
from dat_mesh.protocol.channels import sender_of
from dat_mesh.protocol.keyexpr import KeyParts, parse_key
from dat_mesh.protocol.segment import DROP_HEAD, Chunk
from dat_mesh.sim.simulator import Record
from dat_mesh.spec.membership import Membership, apply_transition, schedule
from dat_mesh.spec.scenario import Scenario

#: A sender over this many messages a second towards one receiver, or over FLOOD_FACTOR times
#: the rounds that receiver advanced in that second (plus FLOOD_FLOOR), floods it. A genuine
#: one sends one estimate a round, re-sends at most every 5 ms while a round waits and answers
#: a neighbour left behind once per 5 ms: a few times the round rate at most.
FLOOD_FACTOR = 4
FLOOD_FLOOR = 1000
BUCKET_NS = 500_000_000  # arrivals are counted per half second; a second is two buckets
#: Drop reasons that no genuine sender causes: each refusal is an intrusion, named by the key's
#: sender (who the message claims to be). The others (late, stale and duplicate copies, a round
#: outside the receiver's window, a sequence jump) occur in healthy runs too: they are counted,
#: and a message behind them is judged by its provenance (see :func:`_provenance`).
HOSTILE = frozenset({"auth", "undecodable", "schema", "version", "non_finite", "sender_mismatch",
                     "dimension", "oversize", "bound", "not_target", "not_neighbour", "not_agent",
                     "derivative", "command"})
#: A message a receiver took at time t is judged by its sender's own record when that record
#: runs on past t (on one host's clock a message is recorded sent before it is recorded
#: taken), by this much more [s] when the sender streamed its record from another host (whose
#: clock may differ by this).
PROVENANCE_SLACK = 2.0
#: A killed process loses the records of its last flush interval (the chunk it had not
#: written): its messages from that long after its record stops are not denied by it [s].
LOST_WITH_A_KILL = 2 * FLUSH_EVERY
#: Intrusions remembered in full (the rest are counted in the first of their kind).
MAX_ITEMS = 64
#: Tolerance of a claimed phi against the scenario's (the agents' rotation between exact anchors
#: drifts a few ulps; a forged phi is off by its forgery).
PHI_TOL = 1e-9

# where an x of the record came from
SRC_NONE, SRC_SENT, SRC_TAKEN, SRC_CLAIM = 0, 1, 2, 3


@dataclass
class SegmentInfo:
    """One process incarnation's segment, as it was found."""

    identity: str
    inc: int
    chunks: int = 0
    records: int = 0
    clean_end: bool = False  # its final chunk (the process ended, not killed)
    missing: list[int] = field(default_factory=list)  # chunk seqs that never arrived
    damage: str | None = None  # a cut or bad chunk at the end of the file
    streamed: bool = False  # it came over the network (a process on another host)
    t0: int | None = None
    t1: int | None = None
    last_round: int | None = None  # the newest round of its rows or sent estimates

    def as_dict(self) -> dict:
        return {"identity": self.identity, "inc": self.inc, "chunks": self.chunks,
                "records": self.records, "clean_end": self.clean_end, "missing": self.missing,
                "damage": self.damage, "last_round": self.last_round}


@dataclass
class Finding:
    """One kind of thing the evidence shows, by whom: counted, the first described."""

    sender: str  # the identity the evidence points at (who sealed it, or whose key it claims)
    reason: str
    key: str
    detail: str
    count: int = 0
    applied: bool = False  # it changed what an agent computed (a verdict reason)
    t: float | None = None  # run time of the first
    receivers: set[str] = field(default_factory=set)

    def as_dict(self) -> dict:
        return {"sender": self.sender, "reason": self.reason, "key": self.key,
                "detail": self.detail[:300], "count": self.count, "applied": self.applied,
                "t": self.t, "receivers": sorted(self.receivers)}


#: an estimate as the evidence keeps it: sender, incarnation, round, x, x's bytes
_Decoded = tuple[int, int, int, np.ndarray, bytes]


@dataclass(slots=True)  # one per agent-round of the run
class _Est:
    """The distinct values one sender sealed for one round of one incarnation."""

    values: dict[bytes, np.ndarray] = field(default_factory=dict)  # x bytes -> x
    sent: set[bytes] = field(default_factory=set)  # values its own process recorded sending
    taken: dict[bytes, set[str]] = field(default_factory=dict)  # x bytes -> who took it
    first_taken: dict[str, bytes] = field(default_factory=dict)  # receiver -> first value taken
    t: int = 0


class Evidence:
    """Everything a run's segments hold, checked: build with :func:`gather`."""

    def __init__(self, sc: Scenario, run: str, auth: Keyring, phi: np.ndarray,
                 epoch: float | None) -> None:
        self.sc, self.run, self.auth = sc, run, auth
        self.n, self.p, self.K = sc.network.agents, sc.signals.dim, sc.n_rounds
        self.epoch = epoch
        self.phi = phi  # (K, n, p): the scenario's references
        self.segments: dict[tuple[str, int], SegmentInfo] = {}
        self.findings: dict[tuple[str, str, str], Finding] = {}
        self.est: dict[tuple[int, int, int], _Est] = {}  # (agent, inc, k)
        self.rows: dict[int, dict[int, list[Any]]] = defaultdict(dict)  # agent -> k -> row
        self.host_rows: list[tuple[int, bytes]] = []  # (host, host telemetry payload)
        self.drops: dict[str, Counter[str]] = defaultdict(Counter)  # receiver -> reason counts
        self.msgs: dict[str, Counter[str]] = defaultdict(Counter)  # process -> what it recorded
        self.sent_cmds: list[tuple[int, str, str | None, int]] = []  # (t_ns, cmd, target, seq)
        self.sent_cmd_seqs: set[int] = set()
        self.sent_meta_seqs: set[int] = set()
        # the sampled rows and statuses on the wire: (recorder, t_ns, opened payload, hash)
        self.tel: list[tuple[str, int, bytes, int]] = []
        self.status: list[tuple[str, int, bytes, int]] = []
        self.events: dict[str, list[tuple[int, str, dict]]] = defaultdict(list)
        self.arrivals: dict[tuple[str, str], Counter[int]] = defaultdict(Counter)  # (recv, key)
        # recorder (agent or host) -> bucket -> rounds it sent, for the flood rate
        self.own_rounds: dict[str, Counter[int]] = defaultdict(Counter)
        self.host_k: dict[str, int] = {}  # host -> the last round counted in own_rounds
        self.opened: dict[bytes, bytes | None] = {}  # sealed -> payload (None: not authentic)
        # a run has tens of keys and each estimate sits in its sender's record and in each of
        # its receivers': parsed and decoded once each (bounded, as ``opened`` is)
        self.keys: dict[str, tuple[KeyParts, str] | None] = {}  # key -> (parts, sender)
        self.decoded: dict[bytes, _Decoded | None] = {}
        self.authenticated = auth.secure
        self.untrusted_claims: set[int] = set()  # agents whose rows contradict the evidence
        self.sent_by: dict[str, set[int]] = defaultdict(set)  # wire sender -> hashes it sent
        # (receiver, sender, key, t, hash, taken, the incarnation an estimate names)
        self.received: list[tuple[str, str, str, int, int, bool, int | None]] = []
        self.by_round: dict[tuple[int, int], list[_Est]] = defaultdict(list)  # (agent, k)
        # what the recording holds: every message as its sender sent it, and those taken that
        # no sender sent (forgeries), with their times: (t_ns, key, opened payload, hash)
        self.wire_sent: list[tuple[int, str, bytes, int]] = []
        self.wire_taken: list[tuple[int, str, bytes, int]] = []
        self.refused: list[tuple[int, str, str, bytes]] = []  # (t_ns, key, reason, head)

    # ------------------------------------------------------------ helpers
    def key(self, key: str) -> tuple[KeyParts, str] | None:
        """A key of this run parsed, with the identity that alone may seal on it ("?": none)."""
        if key in self.keys:
            return self.keys[key]
        parts = parse_key(key)
        out = None if parts is None or parts.run != self.run else (parts, sender_of(parts) or "?")
        if len(self.keys) < 100_000:
            self.keys[key] = out
        return out

    def estimate(self, payload: bytes, agent: int) -> _Decoded | None:
        """An estimate payload on ``est/<agent>``: sender, incarnation, round, x and x's bytes."""
        got = self.decoded.get(payload, False)
        if got is not False:
            return got  # type: ignore[return-value]  # a cached result (None: undecodable)
        try:
            m = wire.decode_estimate(payload, key_agent=agent, dim=self.p)
            x = np.asarray(m.x, float)
            out: _Decoded | None = (m.sender, m.inc, m.k, x, x.tobytes())
        except WireError:
            out = None
        if len(self.decoded) < 2_000_000:
            self.decoded[payload] = out
        return out

    def run_time(self, t_ns: int) -> float | None:
        return None if self.epoch is None else t_ns / 1e9 - self.epoch

    def find(self, sender: str, reason: str, key: str, detail: str, t_ns: int | None = None,
             receiver: str | None = None, applied: bool = False, count: int = 1) -> Finding:
        """Count one finding (the first of a kind is described, the rest counted)."""
        fk = (sender, reason, key)
        f = self.findings.get(fk)
        if f is None:
            if len(self.findings) >= MAX_ITEMS:
                fk = (sender, reason, "*")
                f = self.findings.get(fk)
            if f is None:
                f = self.findings[fk] = Finding(sender, reason, key if fk[2] != "*" else "*",
                                                detail, t=None if t_ns is None else
                                                self.run_time(t_ns))
        f.count += count
        f.applied = f.applied or applied
        if receiver is not None:
            f.receivers.add(receiver)
        return f

    def open(self, key: str, sealed: bytes) -> bytes | None:
        """The payload of a sealed sample if its notary tag checks out (cached by its bytes)."""
        got = self.opened.get(sealed, b"")
        if got != b"":
            return got
        try:
            out: bytes | None = self.auth.open(key, sealed)
        except WireError:
            out = None
        if len(self.opened) < 2_000_000:
            self.opened[sealed] = out
        return out


# ---------------------------------------------------------------------- reading
def _chunks(folder: Path, run: str, ev: Evidence) -> dict[tuple[str, int], list[Chunk]]:
    """Every whole chunk in ``folder``, by (identity, incarnation), in sequence order; a
    streamed file's chunks must be its identity's (a process streams only its own)."""
    by: dict[tuple[str, int], dict[int, Chunk]] = defaultdict(dict)
    damage: dict[tuple[str, int], str] = {}
    streamed: set[tuple[str, int]] = set()
    for read in seg.iter_segments(folder):
        stem = read.path.name.removesuffix(".seg")
        owner, _, tail = stem.rpartition(".")
        for c in read.chunks:
            if c.run != run:
                ev.find(c.identity, "segment", read.path.name, f"a chunk of run {c.run!r}")
                continue
            if tail == "streamed" and ident.on_wire(c.identity) != ident.on_wire(owner):
                ev.find(owner, "segment", read.path.name,
                        f"streamed a chunk of {c.identity}'s segment")
                continue
            by[(c.identity, c.inc)].setdefault(c.seq, c)
            if tail == "streamed":
                streamed.add((c.identity, c.inc))
        if read.damage is not None:
            where = (read.chunks[-1].identity, read.chunks[-1].inc) if read.chunks else (owner, 0)
            damage[where] = f"{read.damage} ({read.trailing_bytes} bytes after the last whole chunk)"
    out: dict[tuple[str, int], list[Chunk]] = {}
    for whose, chunks in by.items():
        seqs = sorted(chunks)
        info = ev.segments[whose] = SegmentInfo(*whose)
        info.chunks = len(seqs)
        info.missing = sorted(set(range(seqs[-1] + 1)) - set(seqs)) if seqs else []
        info.clean_end = any(chunks[s].last for s in seqs)
        info.damage = damage.get(whose)
        info.streamed = whose in streamed
        out[whose] = [chunks[s] for s in seqs]
        info.records = sum(len(c.recs) for c in out[whose])
        ts = [c.t0 for c in out[whose] if c.recs] + [c.t1 for c in out[whose] if c.recs]
        info.t0, info.t1 = (min(ts), max(ts)) if ts else (None, None)
    return out


def gather(sc: Scenario, run: str, folder: Path, auth: Keyring, phi: np.ndarray,
           epoch: float | None) -> Evidence:
    """Read and check every segment of ``folder``: the evidence of the run."""
    with collector_paused():
        return _gather(sc, run, folder, auth, phi, epoch)


@contextmanager
def collector_paused() -> Iterator[None]:
    """The cycle collector off while a run is judged: millions of small objects live until
    the verdict, none in a cycle, and with the collector on its passes over them took as long
    as the reading (measured: 2 s of 4 for a 7,000-round Fig. 4 run). Judge the whole run
    inside it, record and recording too: a collection after ``gather`` pays the same."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def _gather(sc: Scenario, run: str, folder: Path, auth: Keyring, phi: np.ndarray,
            epoch: float | None) -> Evidence:
    ev = Evidence(sc, run, auth, phi, epoch)
    for (who, _inc), chunks in sorted(_chunks(folder, run, ev).items()):
        for c in chunks:
            for r in c.recs:
                _take_record(ev, who, c.inc, r)
            c.recs = []  # taken: what is kept is in ev (a run's records are 10^5-10^7)
    for (who, inc), info in ev.segments.items():
        a = ident.agent_of(who)
        if a is not None:
            ks = [k for (aa, ii, k) in ev.est if aa == a and ii == inc]
            rows = [k for k in ev.rows.get(a, {})]
            info.last_round = max(ks + rows) if ks or rows else None
    _equivocation(ev)
    _provenance(ev)
    _floods(ev)
    _check_rows(ev)
    _check_samples(ev)
    _check_statuses(ev)
    return ev


def _take_record(ev: Evidence, who: str, inc: int, r: list[Any]) -> None:
    kind, t = r[0], r[1]
    if kind in (seg.SENT, seg.TOOK):
        key, sealed = r[2], r[3]
        ev.msgs[who]["sent" if kind == seg.SENT else "took"] += 1
        _sealed(ev, who, kind == seg.SENT, key, sealed, t)
    elif kind == seg.DROP:
        key, reason, head, size = r[2], r[3], r[4], r[5]
        ev.drops[who][reason] += 1
        ev.arrivals[(who, key)][int(t // BUCKET_NS)] += 1
        if reason in HOSTILE:
            ev.refused.append((t, key, reason, head))
            parts = parse_key(key)
            claimed = (sender_of(parts) if parts is not None else None) or "?"
            ev.find(claimed, reason, key, f"refused by {who}: {reason} ({size} bytes)", t, who)
        if size <= DROP_HEAD and reason not in HOSTILE:
            # the whole message is in the record: a refused copy is evidence too (an
            # equivocating sender's genuine copy can be the one refused as stale)
            _sealed(ev, who, False, key, head, t, refused=True)
    elif kind == seg.ROW:
        a = ident.agent_of(who)
        if a is not None and 0 <= r[2] < ev.K:
            ev.rows[a][r[2]] = r
    elif kind == seg.HROWS:
        h = ident.host_of(who)
        if h is not None:
            ev.host_rows.append((h, r[2]))
    elif kind == seg.EVENT:
        ev.events[who].append((t, r[2], r[3]))


def _sealed(ev: Evidence, who: str, sent: bool, key: str, sealed: bytes, t: int,
            refused: bool = False) -> None:
    """A sealed message in ``who``'s record: evidence once its notary tag checks out."""
    got = ev.key(key)
    if got is None:
        return
    parts, sender = got
    if sent:
        if ident.on_wire(who) == sender:
            ev.sent_by[sender].add(hash(sealed))
    elif not refused:
        ev.arrivals[(who, key)][int(t // BUCKET_NS)] += 1
    payload = ev.open(key, sealed)
    est = (ev.estimate(payload, parts.agent)
           if payload is not None and parts.kind == "est" and parts.agent is not None else None)
    if not sent:
        # an estimate says which incarnation sealed it (see _provenance)
        ev.received.append((who, sender, key, t, hash(sealed), not refused,
                            None if est is None else est[1]))
    if payload is None:
        if not refused:  # a genuine receiver took only what passed its own tag: record it
            ev.find(sender, "unverified", key,
                    f"{who} recorded a message whose notary tag does not check", t, who)
            ev.refused.append((t, key, "unverified", sealed[:DROP_HEAD]))
        return
    if sent:
        ev.wire_sent.append((t, key, payload, hash(sealed)))
    elif not refused:
        ev.wire_taken.append((t, key, payload, hash(sealed)))
    if sent and parts.kind == "blk" and ident.host_of(who) is not None:
        # a host sends one block a round to each neighbouring host: count the round once
        k = block_round(payload)
        if k is not None and ev.host_k.get(who) != k:
            ev.host_k[who] = k
            ev.own_rounds[who][int(t // BUCKET_NS)] += 1
    if est is not None:
        _estimate(ev, who, sent, *est, t, refused)
    elif parts.kind == "cmd" and sent and who == ident.SUPERVISOR:
        try:
            c = wire.decode_command(payload)
        except WireError:
            return
        ev.sent_cmds.append((t, c.cmd, parts.name if parts.agent is None else str(parts.agent),
                             c.seq))
        ev.sent_cmd_seqs.add(c.seq)
    elif parts.kind == "cmd" and not refused:
        try:
            c = wire.decode_command(payload)
        except WireError:
            return
        ev.msgs[who][f"cmd:{c.seq}"] += 1
    elif parts.kind == "meta" and sent and who == ident.SUPERVISOR:
        try:
            ev.sent_meta_seqs.add(wire.decode_meta(payload).seq)
        except WireError:
            return
    elif parts.kind == "tel" and not refused:
        ev.tel.append((who, t, payload, hash(sealed)))
    elif parts.kind == "status" and parts.agent is not None and not refused:
        ev.status.append((who, t, payload, hash(sealed)))


def _estimate(ev: Evidence, who: str, sent: bool, sender: int, inc: int, k: int, x: np.ndarray,
              b: bytes, t: int, refused: bool) -> None:
    if not 0 <= k < ev.K:
        return
    e = ev.est.get((sender, inc, k))
    if e is None:
        e = ev.est[(sender, inc, k)] = _Est(t=t)
        ev.by_round[(sender, k)].append(e)
    e.values.setdefault(b, x)
    if sent and ident.agent_of(who) == sender:
        e.sent.add(b)
        ev.own_rounds[who][int(t // BUCKET_NS)] += 1
    elif not refused:
        e.taken.setdefault(b, set()).add(who)
        e.first_taken.setdefault(who, b)


# ---------------------------------------------------------------------- judging
def _equivocation(ev: Evidence) -> None:
    """Two different sealed values from one sender for one round, in any two records."""
    for (a, inc, k), e in ev.est.items():
        if len(e.values) < 2:
            continue
        own = next(iter(e.sent), None)
        forged = [b for b in e.values if b != own] if own is not None else list(e.values)[1:]
        takers = sorted({r for b in forged for r in e.taken.get(b, ())})
        applied = any(e.first_taken.get(r) in forged for r in takers)
        vals = ", ".join(np.array2string(e.values[b], precision=6) for b in list(e.values)[:3])
        f = ev.find(ident.agent(a), "equivocation", f"dat/{ev.run}/est/{a}",
                    f"round {k} (incarnation {inc}): {len(e.values)} different sealed estimates "
                    f"({vals}); the forged one taken by {takers or 'nobody'}", e.t, applied=applied)
        f.receivers.update(takers)  # (beyond MAX_ITEMS kinds it is the sender's "*" finding)


def _provenance(ev: Evidence) -> None:
    """A sealed message a receiver recorded that its sender's own process never sent, while
    that process's record runs on past it: someone else holds the sender's keys (an insider),
    or, in a run without authentication, anyone at all."""
    spans: dict[str, list[tuple[int, int]]] = defaultdict(list)  # what each record covers
    # where a killed incarnation's record stops: what it sent in its last flush interval
    # went with it, while the process of its rejoin (started before its event) has a record
    # that covers those times; a message that says it is that incarnation's, from then, is
    # not denied by the other's record
    cut: dict[str, dict[int, int]] = defaultdict(dict)  # identity -> inc -> its record's end
    gaps: set[str] = set()
    slack = int(PROVENANCE_SLACK * 1e9)
    lost = int(LOST_WITH_A_KILL * 1e9)
    for info in ev.segments.values():
        w = ident.on_wire(info.identity)
        if info.t0 is not None and info.t1 is not None:
            s = slack if info.streamed else 0
            spans[w].append((info.t0 + s, info.t1 - s))
            if not info.clean_end:
                cut[w][info.inc] = info.t1
        if info.missing:
            gaps.add(w)
    for recv, sender, key, t, h, taken, inc in ev.received:
        if sender == "?" or sender in gaps or h in ev.sent_by.get(sender, ()):
            continue
        # an estimate names its incarnation; other messages (telemetry, status) may be any
        # cut incarnation's of the sender
        of = cut.get(sender, {})
        ends = of.values() if inc is None else [of[inc]] if inc in of else []
        if any(end < t <= end + lost for end in ends):
            continue  # lost with a killed incarnation's last chunk
        if not any(t0 <= t <= t1 for t0, t1 in spans.get(sender, ())):
            continue  # no record of the sender covers it (killed, or not kept): no judgement
        parts = parse_key(key)
        hot = parts is not None and parts.kind in ("est", "ctrl", "cmd")
        ev.find(sender, "forged", key, f"sealed as {sender}, which never sent it; "
                f"{'taken' if taken else 'refused'} by {recv}", t, recv,
                applied=taken and hot and recv.startswith("agent-"))


def recorded_messages(ev: Evidence) -> list[tuple[int, str, bytes]]:
    """Every message of the run once, in time order: as its sender sent it, and those that
    receivers took though no process of the run sent them (a forger's)."""
    seen: set[int] = set()
    out = []
    for t, key, payload, h in ev.wire_sent:
        if h not in seen:
            seen.add(h)
            out.append((t, key, payload))
    for t, key, payload, h in ev.wire_taken:
        if h not in seen:
            seen.add(h)
            out.append((t, key, payload))
    out.sort(key=lambda m: m[0])
    return out


def _floods(ev: Evidence) -> None:
    """A sender over its rate towards one receiver in any second: the counts of two
    neighbouring half-second buckets, so a burst is judged whole wherever it falls (a burst
    split by a bucket boundary would otherwise be judged as two halves)."""
    for (recv, key), per_b in ev.arrivals.items():
        own = ev.own_rounds.get(recv, Counter())
        worst: tuple[int, int, int] | None = None  # (excess, n, first bucket)
        for b in sorted(per_b):
            n = per_b[b] + per_b.get(b + 1, 0)
            limit = FLOOD_FLOOR + FLOOD_FACTOR * (own.get(b, 0) + own.get(b + 1, 0))
            if n > limit and (worst is None or n - limit > worst[0]):
                worst = (n - limit, n, b)
        if worst is not None:
            _, n, b = worst
            limit = n - worst[0]
            parts = parse_key(key)
            sender = (sender_of(parts) if parts is not None else None) or "?"
            ev.find(sender, "flood", key, f"{n} messages in one second to {recv} "
                    f"(at most {limit} from a genuine sender)", b * BUCKET_NS, recv)


def _row_x(row: list[Any]) -> np.ndarray:
    return np.asarray(row[3], float)


def _check_rows(ev: Evidence) -> None:
    """Each agent's rows against its sealed estimates, the scenario's phi and x = z + phi."""
    for a, rows in ev.rows.items():
        bad = 0
        first = ""
        for k, row in _suspect_rows(ev, a, rows):
            x, z, phi = (np.asarray(row[i], float) for i in (3, 4, 5))
            why = _row_contradiction(ev, a, k, x, z, phi)
            if why:
                bad += 1
                first = first or f"round {k}: {why}"
        if bad:
            ev.untrusted_claims.add(a)
            ev.find(ident.agent(a), "claim", f"dat/{ev.run}/tel/{a}",
                    f"{bad} row(s) of its record contradict the evidence (first: {first})",
                    count=bad)


def _suspect_rows(ev: Evidence, a: int, rows: dict[int, list[Any]]) -> list[tuple[int, list[Any]]]:
    """The rows of agent a that :func:`_row_contradiction` must look at, in their order: the
    checks that need no per-row lookup run on all rows at once (a run has 10^4-10^6 rows)."""
    items = list(rows.items())
    try:
        X, Z, P = (np.array([r[i] for _, r in items], float) for i in (3, 4, 5))
    except (ValueError, TypeError):
        return items  # ragged or not numbers: row by row
    if not X.shape == Z.shape == P.shape == (len(items), ev.p):
        return items
    ks = np.fromiter((k for k, _ in items), int, len(items))
    ref = ev.phi[ks, a - 1]
    with np.errstate(invalid="ignore"):
        ok = (np.isfinite(X).all(1) & np.isfinite(Z).all(1) & np.isfinite(P).all(1)
              & ((Z + P).view(np.uint64) == X.view(np.uint64)).all(1)  # bit for bit, as sent
              & (~np.isfinite(ref).all(1) | (np.abs(P - ref).max(1) <= PHI_TOL)))
    out = []
    for i, (k, r) in enumerate(items):
        if ok[i]:
            own = [e for e in ev.by_round.get((a, k), ()) if e.sent]
            if not own or any(X[i].tobytes() in e.sent for e in own):
                continue
        out.append((k, r))
    return out


def _row_contradiction(ev: Evidence, a: int, k: int, x: np.ndarray, z: np.ndarray,
                       phi: np.ndarray) -> str:
    """Why a claimed row of agent a at round k is false ("" if it agrees)."""
    if x.shape != (ev.p,) or z.shape != (ev.p,) or phi.shape != (ev.p,):
        return "vectors of the wrong dimension"
    if not (np.isfinite(x).all() and np.isfinite(z).all() and np.isfinite(phi).all()):
        return "non-finite values"
    if (z + phi).tobytes() != x.tobytes():
        return "x is not z + phi"
    ref = ev.phi[k, a - 1]
    if np.isfinite(ref).all() and np.abs(phi - ref).max() > PHI_TOL:
        return f"phi {np.array2string(phi, precision=6)} is not the scenario's " \
               f"{np.array2string(ref, precision=6)}"
    own = [e for e in ev.by_round.get((a, k), []) if e.sent]
    if own and all(x.tobytes() not in e.sent for e in own):
        return "x differs from the estimate it sealed for that round"
    return ""


def _its_own(ev: Evidence, sender: str, h: int) -> bool:
    """Whether a message on the wire is one its sender's own process recorded sending (else
    it is a forgery, named as such by :func:`_provenance`: no claim of the sender's)."""
    return h in ev.sent_by.get(sender, ()) or not ev.sent_by.get(sender)


def _check_samples(ev: Evidence) -> None:
    """The sampled rows on tel/<i> (what the supervisor and the injector took live)."""
    for who, t, payload, h in ev.tel:
        try:
            m = wire.decode_telemetry(payload, dim=ev.p)
        except WireError:
            continue
        if not _its_own(ev, ident.agent(m.sender), h):
            continue
        for row in m.rows:
            if not 0 <= row.k < ev.K:
                ev.find(ident.agent(m.sender), "claim", f"dat/{ev.run}/tel/{m.sender}",
                        f"a row for round {row.k}, beyond the run", t, who)
                continue
            why = _row_contradiction(ev, m.sender, row.k, np.asarray(row.x), np.asarray(row.z),
                                     np.asarray(row.phi))
            if why:
                ev.untrusted_claims.add(m.sender)
                ev.find(ident.agent(m.sender), "claim", f"dat/{ev.run}/tel/{m.sender}",
                        f"telemetry round {row.k}: {why}", t, who)


#: how much earlier than the supervisor's record of its stop an agent may stamp the halt it
#: caused: the two stamps come from two processes, the receiver's taken once it acted, the
#: sender's about when it put; hosts kept by NTP agree within milliseconds
STOP_SLACK_NS = 100_000_000


def _check_statuses(ev: Evidence) -> None:
    """Statuses are claims: a halt by command the supervisor never sent, an accusation the
    record does not bear out, name their writer."""
    # a stop and the status it caused are stamped by two processes, perhaps two machines' clocks
    stops = [t - STOP_SLACK_NS for t, cmd, _, _ in ev.sent_cmds if cmd == "stop"]
    equivocators = {f.sender for f in ev.findings.values() if f.reason == "equivocation"}
    for who, t, payload, h in ev.status:
        try:
            m = wire.decode_status(payload)
        except WireError:
            continue
        if m.sender == "injector":
            continue
        me = ident.agent(m.sender)
        if not _its_own(ev, me, h):
            continue
        key = f"dat/{ev.run}/status/{m.sender}"
        if m.halt == "command" and not any(s <= t for s in stops):
            ev.find(me, "false-stop", key, f"says it was stopped by command at round "
                    f"{m.halt_round}, but the supervisor sent no stop before it", t, who)
        false = [j for j in m.equivocators if ident.agent(j) not in equivocators]
        if false:
            ev.find(me, "false-accusation", key, f"accuses agents {false} of equivocation; the record "
                    "shows none", t, who)


# ---------------------------------------------------------------------- the record
def membership(sc: Scenario, absent: np.ndarray) -> tuple[np.ndarray, np.ndarray, list]:
    """(K, n) running and live by the scenario's schedule, less the rounds an agent was away
    for no scheduled reason (``absent``: a process that died, until its restart ran), and the
    components of the live agents from each change on."""
    K, n = absent.shape
    trans = schedule(sc)
    mem = Membership(np.ones(n, bool), np.ones(n, bool), np.zeros(n, int))
    topo = sc.topology()
    running = np.zeros((K, n), bool)
    live = np.zeros((K, n), bool)
    comps: list[tuple[int, list[list[int]]]] = []
    ti, prev = 0, None
    for k in range(K):
        while ti < len(trans) and trans[ti].k <= k:
            mem = apply_transition(mem, trans[ti])
            ti += 1
        running[k] = mem.running & ~absent[k]
        live[k] = mem.live & ~absent[k]
        key = live[k].tobytes()
        if key != prev:
            comps.append((k, topo.components(live[k])))
            prev = key
    if not comps:
        comps = [(0, topo.components())]
    return running, live, comps


def absences(ev: Evidence, deaths: dict[int, list[float]]) -> np.ndarray:
    """(K, n) the rounds agents were away for no scheduled reason: from the newest round an
    agent's record shows before each of its unexpected deaths (``deaths``: agent -> run times
    the supervisor saw its process end) to the first one after (a restart), or the end."""
    out = np.zeros((ev.K, ev.n), bool)
    if not deaths:
        return out
    h = ev.sc.run.dt
    for a, times in deaths.items():
        ks = np.array(sorted({k for (aa, _, k) in ev.est if aa == a} | set(ev.rows.get(a, {}))),
                      dtype=np.int64)
        for t in times:
            kt = int(t / h)
            before, after = ks[ks <= kt], ks[ks > kt]
            k0 = int(before.max()) + 1 if before.size else 0
            k1 = int(after.min()) if after.size else ev.K
            out[k0:k1, a - 1] = True
    return out


def record(ev: Evidence, deaths: dict[int, list[float]] | None = None) -> tuple[Record, dict]:
    """The networked trajectory in the simulator's shape, from the evidence: x from the sealed
    estimates (the sender's own record first, else its neighbours'), the agents' trusted
    claims where no estimate exists (a real-time catch-up publishes its last ticks only) and
    for z, u, d and the observers; phi from the scenario. Membership is the schedule's, less
    the rounds an agent was away after an unexpected death (``deaths``: agent -> run times its
    process ended): an agent the schedule counts as running whose x of a round is known to no
    record stays a member (its phi counts in the centroid) and only its own error there is
    unknown. Also the per-agent counts of where the rounds came from."""
    sc, K, n, p = ev.sc, ev.K, ev.n, ev.p
    kind = sc.law.kind
    X, Z, U, D = (np.full((K, n, p), np.nan) for _ in range(4))
    EST = np.full((K, n, p), np.nan) if kind != "dat" else None
    XH = np.full((K, n, p), np.nan) if kind == "aa-dat" else None
    SRC = np.zeros((K, n), np.int8)
    newest_inc: dict[tuple[int, int], int] = {}
    for (a, inc, k), e in ev.est.items():
        if newest_inc.get((a, k), -1) > inc:
            continue
        newest_inc[(a, k)] = inc
        own = next(iter(e.sent), None)
        if own is not None:
            X[k, a - 1], SRC[k, a - 1] = e.values[own], SRC_SENT
        else:  # lost with a killed sender's last chunk: as its neighbours took it
            taken = max(e.taken.items(), key=lambda it: len(it[1]), default=None)
            if taken is not None:
                X[k, a - 1], SRC[k, a - 1] = e.values[taken[0]], SRC_TAKEN
    for a, rows in ev.rows.items():
        if a in ev.untrusted_claims:
            continue
        i = a - 1
        for k, row in rows.items():
            if SRC[k, i] == SRC_NONE:
                X[k, i], SRC[k, i] = row[3], SRC_CLAIM
            Z[k, i], U[k, i], D[k, i] = row[4], row[6], row[7]
            if EST is not None and row[8] is not None:
                EST[k, i] = row[8]
            if XH is not None and row[9] is not None:
                XH[k, i] = row[9]
    _host_claims(ev, X, Z, U, D, EST, XH, SRC)
    RUN, LIVE, comps = membership(sc, absences(ev, deaths or {}))
    rounds = np.arange(K)
    rec = Record(rounds, rounds * sc.run.dt, X, Z, ev.phi.copy(), U, D, EST, XH, LIVE, RUN, comps)
    counts = {str(a): {"sent": int((SRC[:, a - 1] == SRC_SENT).sum()),
                       "taken": int((SRC[:, a - 1] == SRC_TAKEN).sum()),
                       "claimed": int((SRC[:, a - 1] == SRC_CLAIM).sum()),
                       "unknown": int((RUN[:, a - 1] & (SRC[:, a - 1] == SRC_NONE)).sum())}
              for a in range(1, n + 1)}
    return rec, counts


def _host_claims(ev: Evidence, X, Z, U, D, EST, XH, SRC) -> None:
    """Agent hosts' rows (claims for the block's inner agents; the boundary agents' x crosses
    in block messages, which the hosts' own records hold)."""
    if not ev.host_rows:
        return
    blocks = ev.sc.host_blocks()
    if blocks is None:
        return
    fields = wire.host_tel_fields(ev.sc.law.kind)
    for h, payload in ev.host_rows:
        if not 0 <= h < len(blocks):
            continue
        try:
            f = wire.decode_host_telemetry(payload, key_host=h, agents=len(blocks[h]), dim=ev.p,
                                           law=ev.sc.law.kind)
        except WireError:
            ev.find(ident.host(h), "claim", f"dat/{ev.run}/htel/{h}", "rows that do not decode")
            continue
        k0, R = f["k0"], f["rounds"]
        k1 = min(ev.K, k0 + R)
        if k1 <= k0:
            continue
        cols = np.asarray(blocks[h]) - 1
        run = f["running"][: k1 - k0]
        for name, A in (("x", X), ("z", Z), ("u", U), ("d", D), ("est", EST), ("xhat", XH)):
            if A is None or name not in fields:
                continue
            blockv = A[k0:k1][:, cols]
            blockv[run] = f[name][: k1 - k0][run]
            A[k0:k1, cols] = blockv
        src = SRC[k0:k1][:, cols]
        src[run & (src == SRC_NONE)] = SRC_CLAIM
        SRC[k0:k1, cols] = src


def reference_phi(sc: Scenario, ref: Record | None) -> np.ndarray:
    """(K, n, p) phi_i(t_k) as the simulator computes it (its record where it has the round;
    the references' exact values elsewhere, equal to a few ulps)."""
    K, n, p = sc.n_rounds, sc.network.agents, sc.signals.dim
    out = np.full((K, n, p), np.nan)
    if ref is not None:
        ks = ref.rounds[ref.rounds < K]
        out[ks] = ref.phi[: ks.size]
    missing = ~np.isfinite(out).all(axis=-1).all(axis=-1)
    if missing.any():
        ks = np.nonzero(missing)[0]
        bank = sc.reference_bank()
        for lo in range(0, ks.size, 65_536):  # bounded memory for long runs
            sel = ks[lo:lo + 65_536]
            out[sel] = bank.value(sel * sc.run.dt)
    return out


# ---------------------------------------------------------------------- the summary's view
def summary_fields(ev: Evidence, counts: dict) -> dict:
    """What the evidence adds to ``summary.json``."""
    intrusions = [f.as_dict() for f in ev.findings.values()]
    cut = []
    for info in ev.segments.values():
        if not info.clean_end or info.missing or info.damage:
            what = []
            if not info.clean_end:
                what.append("no final chunk (the process did not end cleanly: killed)")
            if info.missing:
                what.append(f"chunks {info.missing} never arrived")
            if info.damage:
                what.append(f"a cut chunk at its end: {info.damage}")
            cut.append({**info.as_dict(), "why": "; ".join(what),
                        "ends_at_t": ev.run_time(info.t1) if info.t1 is not None else None})
    return {
        "evidence": {
            "authenticated": ev.authenticated,
            "segments": [i.as_dict() for i in sorted(ev.segments.values(),
                                                     key=lambda i: (i.identity, i.inc))],
            "incomplete_segments": cut,
            "rounds_by_source": counts,
            "untrusted_claims": sorted(ev.untrusted_claims),
            "estimates": len(ev.est),
        },
        "intrusions": intrusions,
        "drops": {who: dict(c) for who, c in sorted(ev.drops.items())},
    }


def verdict_reasons(ev: Evidence) -> list[str]:
    """What the evidence says must fail the verdict: the intrusions that changed what agents
    computed (the others are listed, named, and leave the verdict as the evidence has it)."""
    out = []
    for f in ev.findings.values():
        if f.reason == "equivocation" and f.applied:
            out.append(f"{f.sender} sent two different estimates for one round ({f.count} "
                       f"round(s); {f.detail}): someone else holds its keys, or it is "
                       "compromised; agents computed with the forged values")
        elif f.applied:
            out.append(f"{f.sender}: {f.reason} on {f.key} changed what agents computed "
                       f"({f.detail})")
    return out


def foreign_commands(ev: Evidence) -> list[tuple[str, int]]:
    """Commands agents took that this supervisor never sent: (agent, seq)."""
    out = []
    for who, c in ev.msgs.items():
        if who == ident.SUPERVISOR:
            continue  # what the supervisor heard of it, it caught live
        for name in c:
            if name.startswith("cmd:"):
                seq = int(name[4:])
                if seq not in ev.sent_cmd_seqs:
                    out.append((who, seq))
    return out


def describe(findings: Iterable[dict]) -> list[str]:
    """One line per intrusion, for the console."""
    return [f"{f['sender']}: {f['reason']} on {f['key']} x{f['count']}: {f['detail']}"
            for f in findings]


def tail_error_known(rec: Record) -> float:
    """The largest known error over the record (NaN rounds left out)."""
    e = rec.error()
    return float(np.nanmax(e)) if np.isfinite(e).any() else math.nan
