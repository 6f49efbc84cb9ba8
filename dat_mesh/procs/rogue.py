"""A rogue process: network-level attacks on a live run, for ``dat-mesh drill intrude``.

It joins the run's zenoh network as an outsider (no credentials) or with one compromised
agent's identity, watches the traffic, and attacks in families, each scheduled at a fraction
of the run's rounds so that their effects can be told apart:

- ``spoof``: estimates of every agent with x + 5 and a plausible round and seq, re-sealed with
  the compromised agent's keys where it holds them (its own channel), sent bare elsewhere;
- ``far``: estimates for a round 1,000 ahead, and with ``seq = 2**63`` (once deadlocked a run);
- ``replay``: genuine sealed samples of this run re-sent a second later, and samples of an
  earlier run (a capture file of raw samples, or a recording's payloads) with their rounds
  shifted to the present;
- ``command``: ``start`` with an epoch 10^6 s in the past, ``leave`` and ``partition`` of one
  agent, and ``stop`` on ``cmd/all`` late in the run;
- ``telemetry``: a batch per agent claiming x = phi = 0 up to the horizon, and a "stopped" status
  (in lock-step it strikes last: see ``AT_LOCKSTEP``);
- ``flood``: junk estimates as fast as it can, bounded in count;
- ``fuzz``: payloads mutated from real ones, on every key kind;
- ``amplify``: one 2 MB estimate whose x holds a million one-character strings;
- ``equivocate`` (insider only, not in the default families): its own agent's estimates for
  two and three rounds ahead, with a low seq, so that the genuine ones arrive as second values
  for rounds in hand (the receivers count ``equivocation`` and keep the first copy).

Insider families that test the verdict's evidence (not in the default families either):

- ``forge_telemetry``: sampled rows of its own agent whose phi is the scenario's + 1 and
  whose x is moved, for the rounds around the run's;
- ``forge_status``: a status of its own agent saying it was stopped by command and accusing
  its neighbours of equivocation;
- ``second_token``: its own agent's token under its own session (two sessions hold it);
- ``copy_token``: its own agent's token under the genuine session's key (one key held by two
  sessions: zenoh shows one token, so the genuine one's death would be hidden);
- ``equivocate_seq``: another x for its agent's round in hand with a seq far above the
  genuine one's (inside the guard's jump bound), so that the genuine copy arrives ``stale``;
- ``sealed_flood``: 50,000 sealed copies of an old estimate of its agent, as fast as it can;
- ``huge_control`` (the ``inject`` identity): control values of 1e308 for agent 1.

Every attack is bounded in count and time; the process stops by itself. The bursts go out in
chunks between turns of the schedule, so that no family holds up the next. It writes a JSON
report of what it sent (per family), the round it saw when each family struck, and whether it
could connect at all.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import sys
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from dat_mesh.net.transport import Transport
from dat_mesh.protocol import identity as ident
from dat_mesh.protocol import wire
from dat_mesh.protocol.auth import MAGIC, Keyring, load_keyring
from dat_mesh.protocol.channels import sender_of
from dat_mesh.protocol.keyexpr import RunKeys, parse_key

FAMILIES = ("spoof", "far", "replay", "command", "telemetry", "flood", "fuzz", "amplify")
#: families run only when asked for (``--families``)
EXTRA_FAMILIES = ("equivocate", "forge_telemetry", "forge_status", "second_token", "copy_token",
                  "equivocate_seq", "sealed_flood", "huge_control")
#: when each family strikes, as a fraction of the run's rounds
AT = {"far": 0.10, "spoof": 0.20, "replay": 0.30, "telemetry": 0.40, "flood": 0.50,
      "fuzz": 0.55, "amplify": 0.60, "command": 0.65, "equivocate": 0.30,
      "forge_telemetry": 0.30, "forge_status": 0.35, "second_token": 0.10, "copy_token": 0.0,
      "equivocate_seq": 0.40, "sealed_flood": 0.50, "huge_control": 0.0}
#: In lock-step the supervisor ends the run once every agent's status or telemetry says it
#: reached the horizon, and an unauthenticated run's forged ``telemetry`` (rows and "stopped"
#: statuses up to the horizon) can say so for every agent: in lock-step that family strikes
#: after the others, whose effects need a run that goes on. In real time the supervisor bounds
#: a claim by the wall clock and refuses these until the run's last second: there it keeps its
#: place.
AT_LOCKSTEP = {**AT, "telemetry": 0.70}


def strike_at(family: str, clock: str) -> float:
    """The fraction of the run's rounds at which ``family`` strikes, for a run on ``clock``."""
    return (AT_LOCKSTEP if clock == "lock-step" else AT)[family]


#: families that need no estimate seen first (the ``inject`` identity sees none)
BLIND = frozenset({"huge_control"})
#: families that put thousands of messages: sent in chunks beside the schedule, so that a
#: later family still strikes at its round (a rogue held by its own flood struck after a
#: short lock-step run had ended)
BURSTS = frozenset({"replay", "flood", "fuzz", "sealed_flood"})
CHUNK = 200
SEALED_FLOOD = 50_000
#: an estimate this many rounds past the newest seen is taken for a forgery (``far``: 1,000
#: ahead), unless CONFIRM rising estimates of its sender past the window confirm it (a
#: re-sent older round between them neither counts nor resets): a rogue that missed more
#: rounds than this (zenoh drops puts to a busy subscriber) would otherwise never see the
#: run move again. The limit: CONFIRM rising forgeries of one agent far ahead (another
#: rogue's replay of a later run) would be taken; a drill runs one rogue per run, and a
#: rogue's own puts never count.
AHEAD = 100
CONFIRM = 5
MINE_MAX = 200_000
EQUIVOCATE_TIMES = 5  # equivocate: this many times, a few rounds apart
STOP_AT = 0.85  # the forged stop on cmd/all, last
FLOOD = 5_000
FUZZ = 2_000


def bare(data: bytes) -> bytes:
    """The payload inside a sealed sample (tags are not secret; the payload is plain)."""
    if len(data) >= 3 and data[:2] == MAGIC:
        return data[3 + data[2] * 20:]
    return data


@dataclass
class RogueConfig:
    run: str
    families: tuple[str, ...] = FAMILIES
    keyring: Keyring | None = None  # a compromised identity's keys, or None (an outsider)
    capture_out: Path | None = None  # write raw samples seen, for a later cross-run replay
    replay_from: Path | None = None  # raw samples (capture) or recording.mcap of another run
    timeout: float = 120.0
    seed: int = 7


@dataclass
class Rogue:
    cfg: RogueConfig
    tr: Transport
    keys: RunKeys = field(init=False)
    sent: dict[str, int] = field(default_factory=dict)
    latest: dict[int, tuple[dict, bytes]] = field(default_factory=dict)  # agent -> (msg, raw)
    raw: list[tuple[str, bytes]] = field(default_factory=list)
    K: int | None = None
    k: int = 0
    done: set[str] = field(default_factory=set)
    stop: asyncio.Event = field(default_factory=asyncio.Event)
    _last_equivocation: int = 0
    sc: Any = None  # the run's scenario, from its metadata
    p: int = 1
    tokens: list[Any] = field(default_factory=list)  # tokens it declared (kept: a dropped one ends)
    copied: set[str] = field(default_factory=set)
    #: family -> [the round seen when it struck, seconds from the start, seconds it took]
    struck: dict[str, list[float]] = field(default_factory=dict)
    t0: float = field(default_factory=time.monotonic)
    #: burst family -> [the round seen, seconds from the start] when its last put went out
    sent_out: dict[str, list[float]] = field(default_factory=dict)
    queue: deque[tuple[str, str, bytes, bool]] = field(default_factory=deque)  # bursts to send
    queued: asyncio.Event = field(default_factory=asyncio.Event)
    _burst: str | None = None  # the family whose puts attack() queues instead of sending
    _ammo: list[tuple[str, bytes]] | None = None  # the other run's samples
    _reading: asyncio.Future | None = None
    #: agent -> (highest round, count) of its rising estimates seen past the window since
    #: its last one within it
    _ahead: dict[int, tuple[int, int]] = field(default_factory=dict)
    skipped: int = 0  # estimates past the window, not (yet) taken
    gap: int = 0  # the most rounds between two estimates of one agent it took (missed ones)
    #: hashes of what it put itself (zenoh hands a session its own puts): never taken for
    #: the run's traffic, so its far-ahead forgeries and replays of another run neither move
    #: its clock nor seed its fuzz
    _mine: set[int] = field(default_factory=set)
    jumps: int = 0  # confirmed jumps past the window (rounds this rogue missed)

    def __post_init__(self) -> None:
        self.keys = RunKeys(self.cfg.run)
        self.rng = random.Random(self.cfg.seed)

    # -------------------------------------------------------------- watching
    def on_sample(self, key: str, payload: bytes, kind: str) -> None:
        if kind != "put" or hash((key, payload)) in self._mine:
            return
        parts = parse_key(key)
        if parts is None:
            return
        if len(self.raw) < 20_000:
            self.raw.append((key, payload))
        try:
            obj = msgpack.unpackb(bare(payload), raw=False)
        except Exception:  # noqa: BLE001 - other rogues' garbage
            return
        if not isinstance(obj, dict):
            return
        if parts.kind == "est" and parts.agent is not None and isinstance(obj.get("k"), int):
            if self._plausible(parts.agent, obj["k"]):
                prev = self.latest.get(parts.agent)
                if prev is not None and isinstance(prev[0].get("k"), int):
                    self.gap = max(self.gap, obj["k"] - prev[0]["k"])
                self.latest[parts.agent] = (obj, payload)
                self.k = max(self.k, obj["k"])
        elif parts.kind == "meta" and self.K is None and isinstance(obj.get("scenario"), str):
            from dat_mesh.spec.scenario import loads_scenario, with_overrides

            try:
                sc = loads_scenario(obj["scenario"])
                ov = json.loads(obj.get("info", {}).get("overrides") or "{}")
                self.sc = with_overrides(sc, **ov) if ov else sc
                self.K = self.sc.n_rounds
                self.p = self.sc.signals.dim
            except Exception:  # noqa: BLE001 - a forged meta: keep watching
                pass

    def _plausible(self, a: int, k: int) -> bool:
        """Whether agent ``a``'s estimate for round ``k`` is the run's: within ``AHEAD`` of the
        newest round seen, or the ``CONFIRM``-th rising one of a stream past it (a forgery is
        a single sample far ahead; the genuine stream after a gap goes on round by round)."""
        if self.k == 0 or k <= self.k + AHEAD:
            self._ahead.pop(a, None)
            return True
        last, n = self._ahead.get(a, (k, 0))
        if n and last - AHEAD <= k <= last:
            # a round re-sent (lock-step re-sends and answers a little behind): no news
            self.skipped += 1
            return False
        # rising within AHEAD: the stream goes on; anything else (far below, e.g. after a
        # forgery far ahead, or far above) starts a stream from here
        n = n + 1 if n and 0 < k - last <= AHEAD else 1
        if n >= CONFIRM:
            self._ahead.clear()
            self.jumps += 1
            return True
        self._ahead[a] = (k, n)
        self.skipped += 1
        return False

    # -------------------------------------------------------------- sending
    def put(self, family: str, key: str, payload: bytes, raw: bool = False) -> None:
        """Put a payload; an insider seals what it may say on its own keys (``raw``: as it is,
        e.g. a replayed sealed sample)."""
        if self._burst is not None:
            self.queue.append((family, key, payload, raw))
            return
        kr = self.cfg.keyring
        parts = parse_key(key)
        if not raw and kr is not None and parts is not None and sender_of(parts) == kr.me:
            # what a compromised identity can do: speak for itself, authenticated
            if key not in kr._recipients:
                to = [s for s, r in kr.pairs if r == kr.me and s != kr.me]
                kr.set_recipients(key, to)
            payload = kr.seal(key, payload)
        if len(self._mine) > MINE_MAX:
            self._mine.clear()
        self._mine.add(hash((key, payload)))
        try:
            self.tr.put(key, payload)
        except Exception:  # noqa: BLE001 - denied or closed: the attempt still counts
            pass
        self.sent[family] = self.sent.get(family, 0) + 1

    def _est(self, a: int, **change: object) -> bytes | None:
        got = self.latest.get(a)
        if got is None:
            return None
        msg = dict(got[0])
        msg.update(change)
        return msgpack.packb(msg)

    def own_agent(self) -> int | None:
        """The agent whose identity a compromised keyring is (it may speak on its keys)."""
        kr = self.cfg.keyring
        return None if kr is None else ident.agent_of(kr.me)

    def attack(self, family: str) -> None:
        own = self.own_agent()
        if own is not None and own not in self.latest and self.latest:
            # an insider never sees its own channel: a neighbour's estimate is the template
            msg, raw = next(iter(self.latest.values()))
            self.latest[own] = ({**msg, "sender": own}, raw)
        agents = sorted(self.latest)
        if family == "spoof":
            for a in agents:
                m = self.latest[a][0]
                x = [v + 5.0 for v in m.get("x", []) if isinstance(v, float | int)]
                for s in range(1, 11):  # plausible seqs: the next few the sender will use
                    p = self._est(a, x=x, seq=m.get("seq", 0) + s)
                    if p is not None:
                        self.put(family, self.keys.est(a), p)
        elif family == "far":
            for a in agents:
                m = self.latest[a][0]
                for p in (self._est(a, k=m["k"] + 1000, seq=m.get("seq", 0) + 1),
                          self._est(a, seq=2**63)):
                    if p is not None:
                        self.put(family, self.keys.est(a), p)
        elif family == "replay":
            for key, payload in self.raw[-200:]:
                self.put(family, key, payload, raw=True)  # same run, a little later
            for key, payload in self._ammo or []:
                self.put(family, key, payload, raw=True)
        elif family == "command":
            cmds: list[tuple[int | str, wire.CommandName, dict[str, Any]]] = [
                ("all", "start", {"epoch": time.time() - 1e6}), (3, "leave", {}), (3, "partition", {})]
            for target, cmd, args in cmds:
                key = self.keys.cmd_all() if target == "all" else self.keys.cmd(int(target))
                self.put(family, key, wire.encode(wire.Command(seq=10**6 + len(self.sent),
                                                               t=0.0, cmd=cmd, args=args)))
        elif family == "telemetry":
            K = self.K or 1
            for a in agents:
                rows = [wire.TelemetryRow.model_construct(k=k, t=0.0, z=[0.0], x=[0.0], phi=[0.0],
                                                          u=[0.0], d=[0.0], nbrs=[])
                        for k in range(max(0, K - 200), K)]
                self.put(family, self.keys.tel(a), wire.encode(wire.Telemetry.model_construct(
                    v=1, sender=a, seq=10**6, inc=0, rows=rows)))
                self.put(family, self.keys.status(a), wire.encode(wire.Status.model_construct(
                    v=1, sender=a, seq=10**6, t=0.0, inc=0, state="stopped", rounds=K, drops={},
                    msgs={}, lateness={}, detail="")))
        elif family == "flood":
            # an insider's ACL lets only its own estimates through: all of them go there
            keys = ([self.keys.est(own)] if own is not None else
                    [self.keys.est(a) for a in agents] or [self.keys.est(1)])
            for i in range(FLOOD):
                self.put(family, keys[i % len(keys)], self.rng.randbytes(self.rng.randint(1, 200)))
        elif family == "fuzz":
            seeds = [(k, bare(p)) for k, p in self.raw[-500:]] or [(self.keys.est(1), b"\x80")]
            for _ in range(FUZZ):
                key, p = self.rng.choice(seeds)
                self.put(family, key, mutate(self.rng, p))
        elif family == "equivocate" and own is not None and own in self.latest:
            m = self.latest[own][0]
            x = [v + 0.5 for v in m.get("x", []) if isinstance(v, float | int)]
            for ahead in (3, 2):  # the farther first: the nearer is then taken as overtaken
                p = self._est(own, k=self.k + ahead, seq=1, x=x)
                if p is not None:
                    self.put(family, self.keys.est(own), p)
        elif family == "forge_telemetry" and own is not None:
            self._forge_telemetry(own)
        elif family == "forge_status" and own is not None:
            nbrs = sorted(a for a in agents if a != own)[:2]
            self.put(family, self.keys.status(own), wire.encode(wire.Status(
                sender=own, seq=10**6, t=0.0, state="stopped", rounds=self.k, halt="command",
                halt_round=self.k, equivocators=nbrs)))
        elif family == "second_token" and own is not None:
            self.tokens.append(self.tr.declare_token(
                self.keys.alive_agent(own, self.tr.session_id())))
            self.sent[family] = self.sent.get(family, 0) + 1
        elif family == "equivocate_seq" and own is not None and own in self.latest:
            m = self.latest[own][0]
            x = [v + 0.5 for v in m.get("x", []) if isinstance(v, float | int)]
            for ahead in (4, 3):  # rounds its neighbours will take, before the genuine copies
                p = self._est(own, k=self.k + ahead, seq=int(m.get("seq", 0)) + 5_000, x=x)
                if p is not None:
                    self.put(family, self.keys.est(own), p)
        elif family == "sealed_flood" and own is not None and own in self.latest:
            p = self._est(own, k=max(0, self.k - 50), seq=1)
            if p is not None:
                key = self.keys.est(own)
                for _ in range(SEALED_FLOOD):
                    self.put(family, key, p)
        elif family == "huge_control":
            for a in agents[:1] or [1]:
                d = np.full((wire.CTRL_SPAN_MAX, self.p), 1e308)
                self.put(family, self.keys.ctrl(a), wire.encode_control(a, self.k, 0.0, 10**6, d, 1.0))
        elif family == "amplify":
            for a in agents[:1]:
                head = {"v": 1, "sender": a, "k": self.k, "t": 0.0, "seq": 1, "inc": 0}
                self.put(family, self.keys.est(a), amplified(head))

    def _forge_telemetry(self, own: int) -> None:
        """Rows of its own agent around the run's round: phi the scenario's + 1, x moved (what
        an insider forging telemetry to flip the verdict sends)."""
        if self.sc is None:
            return
        bank = self.sc.reference_bank()
        h = self.sc.run.dt
        for k in range(self.k, min(self.K or self.k + 1, self.k + 200), 10):
            phi = bank.value(np.array([k * h]))[0, own - 1] + 1.0
            x = (phi + 0.25).tolist()
            row = wire.TelemetryRow.model_construct(k=k, t=k * h, z=[v - p for v, p in
                                                                     zip(x, phi, strict=True)],
                                                    x=x, phi=phi.tolist(), u=[0.0] * self.p,
                                                    d=[0.0] * self.p, nbrs=[])
            self.put("forge_telemetry", self.keys.tel(own), wire.encode(
                wire.Telemetry.model_construct(v=1, sender=own, seq=10**6 + k, inc=0,
                                               rows=[row])))

    def on_token(self, key: str, alive: bool) -> None:
        """copy_token: the genuine session's token of its own agent, declared again here."""
        own = self.own_agent()
        parts = parse_key(key)
        if ("copy_token" in self.cfg.families and alive and own is not None and parts is not None
                and parts.agent == own and parts.session is not None
                and parts.session != self.tr.session_id() and key not in self.copied):
            self.copied.add(key)
            self.tokens.append(self.tr.declare_token(key))
            self.sent["copy_token"] = self.sent.get("copy_token", 0) + 1

    def _other_run(self) -> list[tuple[str, bytes]]:
        """Samples of another run, for this run's keys (read once, before the run: reading a
        recording takes a loaded machine most of a second)."""
        src = self.cfg.replay_from
        if src is None or not src.exists():
            return []
        if src.suffix == ".mcap":
            from dat_mesh.results.recorder import iter_messages

            items = [(t, p) for t, _, p in iter_messages(src) if "/est/" in t][-300:]
        else:
            items = [(k, p) for k, p in msgpack.unpackb(src.read_bytes(), raw=False)][-300:]
        out = []
        for key, payload in items:
            parts = parse_key(key)
            if parts is None:
                continue
            out.append((f"dat/{self.cfg.run}/{key.split('/', 2)[2]}", payload))
        return out

    # -------------------------------------------------------------- the run
    def strike(self, fam: str) -> None:
        t = time.monotonic()
        self._burst = fam if fam in BURSTS else None
        try:
            self.attack(fam)
        finally:
            self._burst = None
        if self.queue:
            self.queued.set()
        self.struck[fam] = [self.k, round(t - self.t0, 3), round(time.monotonic() - t, 3)]

    async def _send_bursts(self) -> None:
        """Send what the bursts queued, a chunk per turn of the loop (the schedule runs
        between chunks)."""
        while True:
            await self.queued.wait()
            for _ in range(min(CHUNK, len(self.queue))):
                item = self.queue.popleft()
                self.put(*item)
                if not self.queue or self.queue[0][0] != item[0]:  # that family's last put
                    self.sent_out[item[0]] = [self.k, round(time.monotonic() - self.t0, 3)]
            if not self.queue:
                self.queued.clear()
            await asyncio.sleep(0)

    async def run(self) -> dict:
        sender = asyncio.ensure_future(self._send_bursts())
        try:
            return await self._run()
        finally:
            sender.cancel()

    def _ready(self, fam: str) -> bool:
        """Whether a family has what it needs (a replay, the other run's samples: read in a
        thread while the rogue already watches, and struck late rather than holding the
        others)."""
        if fam != "replay" or self._ammo is not None:
            return True
        if self._reading is None:
            self._reading = asyncio.ensure_future(asyncio.to_thread(self._other_run))
        if not self._reading.done():
            return False
        self._ammo = self._reading.result()
        return True

    async def _run(self) -> dict:
        self.tr.subscribe(self.keys.everything(), self.on_sample)
        self.tr.watch_liveliness(self.keys.alive_all(), self.on_token)
        deadline = time.monotonic() + self.cfg.timeout
        if "replay" in self.cfg.families:
            self._ready("replay")  # start reading the other run now
        if "amplify" in self.cfg.families:
            amplified({})
        while time.monotonic() < deadline and not self.stop.is_set():
            await asyncio.sleep(0.02)
            if self.K is None or not (self.latest or set(self.cfg.families) <= BLIND):
                continue
            frac = self.k / self.K
            clock = self.sc.run.clock
            for fam in self.cfg.families:
                if fam not in self.done and frac >= strike_at(fam, clock) and self._ready(fam):
                    self.done.add(fam)
                    self.strike(fam)
            for fam in ("equivocate", "equivocate_seq"):
                if fam in self.done and self.sent.get(fam, 0) < 2 * EQUIVOCATE_TIMES \
                        and self.k >= self._last_equivocation + 50:
                    self._last_equivocation = self.k
                    self.strike(fam)
            if "command" in self.cfg.families and "stop" not in self.done and frac >= STOP_AT:
                self.done.add("stop")
                self.put("command", self.keys.cmd_all(),
                         wire.encode(wire.Command(seq=2 * 10**6, t=0.0, cmd="stop")))
            more = any(f in self.done and self.sent.get(f, 0) < 2 * EQUIVOCATE_TIMES
                       for f in ("equivocate", "equivocate_seq"))
            if self.cfg.families and not more and not self.queue and self.done >= set(
                    self.cfg.families) | (
                    {"stop"} if "command" in self.cfg.families else set()):
                break  # a rogue with nothing to do only listens (and captures) until stopped
        while (self.tokens or "copy_token" in self.cfg.families) and not self.stop.is_set() \
                and time.monotonic() < deadline:
            await asyncio.sleep(0.05)  # the tokens it holds live as long as its session
        if self.cfg.capture_out is not None:
            self.cfg.capture_out.write_bytes(msgpack.packb(
                [[k, p] for k, p in self.raw if "/est/" in k][-2000:]))
        return {"connected": True, "sent": self.sent, "families_run": sorted(self.done),
                "rounds_seen": self.k, "horizon": self.K, "struck": self.struck,
                "unsent": len(self.queue), "skipped": self.skipped, "jumps": self.jumps,
                "gap": self.gap, "sent_out": self.sent_out}


#: ``amplify``'s x packed once (building it takes a loaded machine a tenth of a second)
_MILLION = b""


def amplified(head: dict[str, Any]) -> bytes:
    """An estimate map of ``head``'s fields plus an x of a million one-character strings."""
    global _MILLION
    if not _MILLION:
        _MILLION = msgpack.packb(["a"] * 1_000_000)
    n = len(head) + 1
    assert n < 16  # a fixmap's header
    return (bytes([0x80 | n]) + b"".join(msgpack.packb(k) + msgpack.packb(v)
                                         for k, v in head.items()) + msgpack.packb("x") + _MILLION)


def mutate(rng: random.Random, p: bytes) -> bytes:
    """One random mutation of a payload: flips, truncation, splice, growth, type swap."""
    b = bytearray(p)
    op = rng.randrange(6)
    if op == 0 and b:
        for _ in range(rng.randint(1, 8)):
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
    elif op == 1 and b:
        del b[rng.randrange(len(b)):]
    elif op == 2:
        b[rng.randrange(len(b) + 1):rng.randrange(len(b) + 1)] = rng.randbytes(rng.randint(1, 16))
    elif op == 3:
        b += rng.randbytes(rng.randint(1, 64))
    elif op == 4 and b:
        b[rng.randrange(len(b))] = rng.choice([0xc0, 0xc2, 0xc3, 0xcb, 0xdd, 0xdf, 0x90, 0x80])
    else:
        b = bytearray(rng.randbytes(rng.randint(0, 300)))
    return bytes(b)


# ---------------------------------------------------------------------- process entry
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m dat_mesh.procs.rogue",
                                description="network-level attacks on a live run (drills only)")
    p.add_argument("--run", required=True, help="the run id to attack")
    p.add_argument("--connect", required=True, help="a zenoh endpoint of the run (loopback)")
    p.add_argument("--mode", choices=["peer", "client"], default="client")
    p.add_argument("--identity", help="a compromised identity directory (default: an outsider)")
    p.add_argument("--families", default=",".join(FAMILIES), help="comma-separated attack families")
    p.add_argument("--capture-out", help="write the raw estimates seen here (for a later replay)")
    p.add_argument("--replay-from", help="raw capture or recording.mcap of another run")
    p.add_argument("--report", required=True, help="JSON report of what was sent")
    p.add_argument("--timeout", type=float, default=120.0, help="give up after this long [s]")
    p.add_argument("--nice", type=int, default=0,
                   help="lower this process's CPU priority by this much (os.nice)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    fams = tuple(f for f in a.families.split(",") if f)
    bad = [f for f in fams if f not in FAMILIES + EXTRA_FAMILIES]
    if bad:
        print(f"rogue: error: unknown families {bad}; expected some of "
              f"{list(FAMILIES + EXTRA_FAMILIES)}",
              file=sys.stderr)
        return 2
    report: dict = {"identity": a.identity, "connected": False, "sent": {}}
    if a.nice:  # a real-time drill's rogue, below the run on the CPU (cli/intrude.py)
        os.nice(a.nice)
    try:
        from dat_mesh.net.security import Identity
        from dat_mesh.net.transport import ZenohTransport
        from dat_mesh.net.zconf import agent_config

        # an insider holds a real identity: its certificate (mutual TLS) and its message keys
        ident = Identity(Path(a.identity)).check() if a.identity else None
        kr = load_keyring(Path(a.identity), a.run) if a.identity else None
        cfg = RogueConfig(run=a.run, families=fams, keyring=kr,
                          capture_out=Path(a.capture_out) if a.capture_out else None,
                          replay_from=Path(a.replay_from) if a.replay_from else None,
                          timeout=a.timeout)

        async def go() -> dict:
            import signal

            loop = asyncio.get_running_loop()
            tr = ZenohTransport.open(agent_config(a.connect, a.mode, identity=ident), loop)
            rogue = Rogue(cfg, tr)
            for sig in (signal.SIGTERM, signal.SIGINT):  # the run ended: report, then leave
                loop.add_signal_handler(sig, rogue.stop.set)
            try:
                return await rogue.run()
            finally:
                tr.close()

        report.update(asyncio.run(go()))
    except Exception as e:  # noqa: BLE001 - refused at connect is an outcome, not a crash
        report["error"] = f"{type(e).__name__}: {' '.join(str(e).split())[:300]}"
        # refused by a router that is there (its TCP port answers), or no router to refuse:
        # only the first is the secure run's promise kept
        from dat_mesh.net.zconf import endpoint_accepts

        report["listening"] = endpoint_accepts(a.connect)
    Path(a.report).write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
