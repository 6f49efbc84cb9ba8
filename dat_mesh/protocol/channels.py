"""Who talks to whom: the one table of a run's channels.

Every message of a run is a :class:`Flow`: a key (relative to ``dat/<run>/``), the one
identity that may put it, and the identities that take it. The table is built once per run
from the scenario's graph, its injection targets, the agents open to ``dat-mesh inject`` and
its agent hosts (:meth:`RunChannels.of_scenario`), and everything that must agree is read
from it:

- each node's access control (:meth:`RunChannels.role`: what an identity may put, receive
  and declare, from which :mod:`dat_mesh.net.security` writes the ACLs),
- the message keys each identity holds (:meth:`RunChannels.wire_peers`: the pairs of
  :mod:`dat_mesh.protocol.auth`),
- whom a put is sealed for (:meth:`RunChannels.recipients`): its receivers and the
  supervisor, the run's notary, whose tag lets the record prove who sent a message (a
  receiver holds the pair key towards itself, so its own tag proves nothing to a third party).

:func:`sender_of` is the same rule read from a key alone (a receiver knows the key, not the
run's table): a test checks it against every flow of the table.

=============  ==============================================  ========================================
identity       puts (and declares)                              takes
=============  ==============================================  ========================================
agent-<i>      est/i, tel/i, status/i; token alive/agent/i/*    est/j of its neighbours, ctrl/i, cmd/i,
                                                                cmd/all, meta/run
injector       ctrl/t of its targets, status/injector;          tel/t, status/t of its targets,
               token alive/injector                             cmd/all, meta/run
inject         ctrl/i of the injectable agents (as injector)    tel/i of the injectable agents,
                                                                cmd/all, meta/run
host-<h>       blk/h/b of its neighbouring hosts b, htel/h,     blk/b/h, cmd/all, meta/run
               hstatus/h; tokens alive/agent/a/* of its block
supervisor     cmd/i, cmd/all, meta/run; token alive/supervisor everything (the monitor)
router         everything (it forwards)                         everything
=============  ==============================================  ========================================

Every process also puts ``seg/<its identity>`` (its segment chunks, for the supervisor, when
it was started by hand: :mod:`dat_mesh.procs.segments`). An agent's token carries the session
that declares it (``alive/agent/i/<session>``), so two sessions holding one identity's token
show as two tokens.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from dat_mesh.protocol import identity as ident
from dat_mesh.protocol.identity import INJECT, INJECTOR, ROUTER, SUPERVISOR
from dat_mesh.protocol.keyexpr import KeyParts

#: what the supervisor and the router may put or take: everything under the run's prefix
EVERYTHING = "**"


@dataclass(frozen=True, slots=True)
class Flow:
    """One key of the run: ``sender`` alone may put it (or declare it, for a token), and
    ``receivers`` take it."""

    key: str
    sender: str
    receivers: tuple[str, ...] = ()
    token: bool = False


@dataclass(frozen=True, slots=True)
class Role:
    """What one identity may do, as keys relative to ``dat/<run>/`` (``**``: all of them)."""

    name: str
    puts: tuple[str, ...]
    receives: tuple[str, ...]
    tokens: tuple[str, ...] = ()


class RunChannels:
    """The flows of one run; agents are 1-based, hosts 0-based.

    ``neighbours``: each agent's neighbours; ``targets``: the agents the scenario's
    injections reach (served by the injector process); ``injectable``: the agents a control
    value may reach at all (targets and ``run.injectable``, open to ``dat-mesh inject``);
    ``blocks``: each agent host's agents, when the agents run in hosts (then there is no
    injector: a host evaluates its block's disturbances itself).
    """

    def __init__(self, agents: int, neighbours: Mapping[int, Iterable[int]],
                 targets: Iterable[int] = (), injectable: Iterable[int] = (),
                 blocks: list[list[int]] | None = None) -> None:
        self.agents = agents
        self.neighbours = {a: sorted(set(neighbours.get(a, ()))) for a in range(1, agents + 1)}
        self.blocks = blocks
        self.targets = sorted(set(targets)) if blocks is None else []
        self.injectable = sorted(set(injectable) | set(self.targets)) if blocks is None else []
        self.flows: list[Flow] = self._flows()
        self._by_key = {f.key: f for f in self.flows}

    @classmethod
    def of_scenario(cls, sc: Any) -> RunChannels:
        """The table of scenario ``sc``: its graph, injection targets, injectable agents
        and agent hosts."""
        from dat_mesh.spec.injection import injectable, resolve

        topo = sc.topology()
        n = sc.network.agents
        nbrs = {i + 1: [j + 1 for j in topo.neighbours(i)] for i in range(n)}
        targets = {int(a) + 1 for r in resolve(sc) for a in r.targets}
        return cls(n, nbrs, targets, injectable(sc), sc.host_blocks())

    # ------------------------------------------------------------ the table
    def processes(self) -> list[str]:
        """The identities that run as processes of the run (agents or hosts, the injector)."""
        if self.blocks is not None:
            return [ident.host(h) for h in range(len(self.blocks))]
        return ([INJECTOR] if self.targets else []) + [ident.agent(a) for a in
                                                       range(1, self.agents + 1)]

    def identities(self) -> list[str]:
        """Every identity of the run: the supervisor, the router, ``inject`` and the processes."""
        return [SUPERVISOR, ROUTER, INJECT, *self.processes()]

    def host_peers(self) -> dict[int, list[int]]:
        """Agent hosts -> the hosts their agents have neighbours in (empty without hosts)."""
        if self.blocks is None:
            return {}
        host = {a: h for h, ids in enumerate(self.blocks) for a in ids}
        out: dict[int, set[int]] = {h: set() for h in range(len(self.blocks))}
        for a, nb in self.neighbours.items():
            for b in nb:
                if host[a] != host[b]:
                    out[host[a]].add(host[b])
        return {h: sorted(v) for h, v in out.items()}

    def _flows(self) -> list[Flow]:
        procs = self.processes()
        listeners = (*procs, *((INJECT,) if self.blocks is None else ()))
        out = [Flow("cmd/all", SUPERVISOR, tuple(listeners)),
               Flow("meta/run", SUPERVISOR, tuple(listeners)),
               Flow("alive/supervisor", SUPERVISOR, token=True)]
        # a process started by hand streams its record to the supervisor (`dat-mesh inject`
        # as the injector it speaks as)
        out += [Flow(f"seg/{p}", p, (SUPERVISOR,)) for p in procs]
        if self.blocks is None:
            out.append(Flow(f"seg/{INJECTOR}", INJECT, (SUPERVISOR,)))
        if self.blocks is not None:
            peers = self.host_peers()
            for h, ids in enumerate(self.blocks):
                me = ident.host(h)
                out += [Flow(f"blk/{h}/{b}", me, (ident.host(b),)) for b in peers[h]]
                out += [Flow(f"htel/{h}", me, (SUPERVISOR,)), Flow(f"hstatus/{h}", me, (SUPERVISOR,))]
                out += [Flow(f"alive/agent/{a}/*", me, token=True) for a in ids]
            return out
        targets, open_to = set(self.targets), set(self.injectable)
        for a in range(1, self.agents + 1):
            me = ident.agent(a)
            watchers = (SUPERVISOR, INJECTOR) if a in targets else (SUPERVISOR,)
            # `inject` reads the sampled telemetry of the agents it may reach: what they applied
            viewers = (*watchers, INJECT) if a in open_to else watchers
            out += [Flow(f"est/{a}", me, tuple(ident.agent(j) for j in self.neighbours[a])),
                    Flow(f"tel/{a}", me, viewers), Flow(f"status/{a}", me, watchers),
                    Flow(f"cmd/{a}", SUPERVISOR, (me,)),
                    Flow(f"alive/agent/{a}/*", me, token=True)]
        for a in self.injectable:
            # the injector serves its targets; `inject` may reach every injectable agent
            senders = (INJECTOR, INJECT) if a in targets else (INJECT,)
            out += [Flow(f"ctrl/{a}", s, (ident.agent(a),)) for s in senders]
        if targets:
            out += [Flow("status/injector", INJECTOR, (SUPERVISOR,)),
                    Flow("alive/injector", INJECTOR, token=True)]
        return out

    # ------------------------------------------------------------ views
    def role(self, name: str) -> Role:
        """What identity ``name`` may put, receive and declare (the ACL's view)."""
        if name == ROUTER:
            return Role(name, (EVERYTHING,), (EVERYTHING,), ("alive/**",))
        puts = tuple(dict.fromkeys(f.key for f in self.flows if f.sender == name and not f.token))
        tokens = tuple(f.key for f in self.flows if f.sender == name and f.token)
        if name == SUPERVISOR:
            return Role(name, puts, (EVERYTHING,), tokens)
        takes = tuple(dict.fromkeys(f.key for f in self.flows if name in f.receivers))
        return Role(name, puts, takes, tokens)

    def acl_peers(self, name: str) -> list[str]:
        """The identities node ``name`` has links that carry something with (its ACL names
        only these): the supervisor and the router, and the other end of each of its flows."""
        if name in (SUPERVISOR, ROUTER):
            return [r for r in self.identities() if r != name]
        out = [SUPERVISOR, ROUTER]
        for f in self.flows:
            if f.token:
                continue
            if f.sender == name:
                out += f.receivers
            elif name in f.receivers:
                out.append(f.sender)
        return [r for r in dict.fromkeys(out) if r != name]

    def recipients(self, key: str) -> list[str]:
        """Whom a put on ``key`` (relative) is sealed for: its receivers as they speak on the
        wire, and the supervisor (the notary: its tag proves the sender to the record)."""
        f = self._by_key.get(key)
        if f is None or f.token:
            raise KeyError(key)
        return list(dict.fromkeys([*(ident.on_wire(r) for r in f.receivers), SUPERVISOR]))

    def wire_peers(self, name: str) -> set[str]:
        """The identities ``name`` (as it speaks on the wire) exchanges sealed messages with,
        either way: the pairs its keys file holds."""
        me = ident.on_wire(name)
        out: set[str] = set()
        for f in self.flows:
            if f.token:
                continue
            sender = ident.on_wire(f.sender)
            ends = {*(ident.on_wire(r) for r in f.receivers), SUPERVISOR}
            if sender == me:
                out |= ends
            elif me in ends:
                out.add(sender)
        out.discard(me)
        return out


def sender_of(parts: KeyParts) -> str | None:
    """The identity that alone may seal a put on a key of this shape, as it speaks on the wire
    (None: nobody puts there). The per-key rule of :class:`RunChannels`, read from the key."""
    if parts.kind in ("est", "tel") and parts.agent is not None:
        return ident.agent(parts.agent)
    if parts.kind == "status":
        return ident.agent(parts.agent) if parts.agent is not None else INJECTOR
    if parts.kind == "ctrl":
        return INJECTOR
    if parts.kind in ("cmd", "meta"):
        return SUPERVISOR
    if parts.kind in ("blk", "htel", "hstatus") and parts.host is not None:
        return ident.host(parts.host)
    if parts.kind == "seg" and parts.name is not None:
        p = ident.parse(parts.name)
        return parts.name if p is not None and p.kind in ("agent", "host", "injector") else None
    return None
