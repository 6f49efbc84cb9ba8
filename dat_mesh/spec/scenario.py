"""Scenario files: TOML parsed to dicts, then validated by pydantic models.

A scenario fixes everything a run needs: clock, step, duration, seed, agents and edges, the law
and its gains, reference signals, injections, membership events and expectations. Invalid
input raises :class:`~dat_mesh.errors.ScenarioError` naming the field, the value and what
was expected; several problems at once raise :class:`~dat_mesh.errors.ScenarioErrors`, one
line each. Types are strict: a string is no number (an integer is a float, and a TOML array
a pair). A path into the scenario counts the items of an array from 1, in file order:
``events[2].t`` is the second ``[[events]]`` table's time; :func:`with_overrides` takes the
same paths (``events[2].t = 9.0``) and tables as mappings (``law = {"alpha": 10}`` changes
alpha alone).
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PositiveInt,
    Strict,
    ValidationError,
    field_validator,
    model_validator,
)

from dat_mesh.errors import DatMeshError, ScenarioError, ScenarioErrors
from dat_mesh.model import signals as sig
from dat_mesh.model.graph import Topology
from dat_mesh.model.laws import LAWS, SWITCHES, LawParams

#: a pair written as a TOML array: tuples are lax about the container only, the items stay strict
Pair = Annotated[tuple[int, int], Strict(False)]
PosFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]


MAX_ROUNDS = 2**53  # a round index k and t_k = k h stay exact in float64


class _Bad(ValueError):
    """A validator's complaint about one field (relative to the model it is raised in), turned
    into a :class:`ScenarioError` by :func:`_translate`."""

    def __init__(self, field: str, value: object, expected: str, *, problem: str | None = None,
                 shown: str | None = None) -> None:
        super().__init__(f"{field}: expected {expected}")
        self.field, self.value, self.expected = field, value, expected
        self.problem, self.shown = problem, shown


class _Bads(ValueError):
    """Several complaints of one validator (each a :class:`_Bad`), reported together."""

    def __init__(self, bads: list[_Bad]) -> None:
        super().__init__("; ".join(str(b) for b in bads))
        self.bads = bads


def _raise_all(bads: list[_Bad]) -> None:
    if len(bads) == 1:
        raise bads[0]
    if bads:
        raise _Bads(bads)


def at(name: str, index: int) -> str:
    """The path of item ``index`` (0-based) of the array ``name``, counted from 1 as a user
    reads a file: ``at("events", 0)`` -> ``"events[1]"``."""
    return f"{name}[{index + 1}]"


class _Model(BaseModel):
    # strict: a string is no number ("1.0" for a float is an error, not a 1.0)
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


class RestartSection(_Model):
    """What the supervisor does when an agent dies unexpectedly (dora-rs restart_policy, ROS
    launch respawn): ``never``, or ``on-failure`` up to ``max_restarts`` times, waiting
    ``backoff`` seconds (doubling each time) and restarting with the last checkpoint."""

    policy: Literal["never", "on-failure"] = "never"
    max_restarts: int = Field(3, ge=0)
    backoff: NonNeg = 0.5


class RunSection(_Model):
    clock: Literal["lock-step", "real-time"] = "lock-step"
    dt: PosFloat = Field(0.001, description="Euler step h in seconds (Remark 10)")
    duration: PosFloat = 30.0
    seed: int = 1
    record_every: int = Field(1, ge=1, description="record one round in this many")
    age_limit: PosFloat = Field(0.05, description="real-time: oldest neighbour estimate used, s")
    compensate: bool = Field(True, description=(
        "real-time: take each neighbour's estimate of the tick's own round when in hand (else "
        "the newest, first order from its xdot up to comp_ticks ticks)"))
    comp_ticks: int = Field(0, ge=0, le=8, description=(
        "real-time: the most ticks an estimate is moved first order by its xdot (0: never; "
        "senders then leave xdot out)"))
    restart: RestartSection = RestartSection()
    #: agents that may receive ad-hoc control inputs (`dat-mesh inject`) besides the targets
    #: of [[injections]]: an agent applies a control value only where the scenario allows it
    injectable: list[int] | Literal["all"] = Field(
        default_factory=list, description="agents open to `dat-mesh inject` besides injection targets")
    stall_timeout: PosFloat = Field(
        60.0, description="lock-step: a round waiting this long [s] fails the run, naming for whom")
    #: the largest |d| an agent applies from its control channel; beyond it a value is refused
    #: (drop reason ``bound``). With damping gamma > 0 the state then stays within about
    #: (alpha deg + limit) / gamma of its start, and finite over any horizon without it.
    control_limit: PosFloat = Field(
        1e6, description="largest control value |d| an agent applies; larger ones are refused")
    #: 10 s by default: measured on shared 2-core VMs, the whole machine pauses for 1-1.7 s at
    #: once, past the 1 s lease, and the links come back by themselves; counting that as a
    #: death dropped a live neighbour's coupling term and left the simulator for good.
    death_grace: float = Field(
        10.0, ge=0.5, le=600.0, description=(
            "lock-step: a due neighbour's (or the injector's) liveliness token gone this long [s] "
            "counts as its death; a shorter absence is waited out (a paused machine)"))
    #: agent hosts: one OS process runs a block of agents. Unset: one process per agent (the
    #: default). An integer H splits agents 1..N into H contiguous blocks of near-equal size;
    #: a list gives each host's agent ids explicitly (every agent in exactly one host).
    hosts: PositiveInt | list[list[int]] | None = Field(
        None, description="agent hosts: a count, or each host's agent ids")

    @model_validator(mode="after")
    def _rounds(self) -> RunSection:
        k = self.duration / self.dt
        if not k < MAX_ROUNDS:
            raise _Bad("dt", self.dt, f"a step giving at most {MAX_ROUNDS:.2g} rounds over run.duration = "
                       f"{self.duration:g} s (this step gives {k:.3g})")
        if round(k) < 1:
            raise _Bad("duration", self.duration, f"at least one step of run.dt = {self.dt:g} s "
                       "(this duration gives 0 rounds)")
        return self

    @model_validator(mode="after")
    def _restart_needs_realtime(self) -> RunSection:
        if self.restart.policy != "never" and self.clock != "real-time":
            raise ValueError("run.restart.policy 'on-failure' needs clock 'real-time' (a "
                             "lock-step round cannot wait for a process that may never return)")
        return self


class NetworkSection(_Model):
    agents: int = Field(ge=1)
    edges: list[Pair]
    lease_ms: int = Field(1000, ge=10)


class ObserverSection(_Model):
    """Disturbance observer (eq. 8) and the exosystem model it assumes (eq. 7)."""

    A: list[list[Finite]]
    C: list[list[Finite]]
    K: list[Finite]


class EsoSection(_Model):
    """Extended state observer gains (eq. 25)."""

    beta1: PosFloat
    beta2: PosFloat


class LawSection(_Model):
    kind: str
    alpha: NonNeg
    gamma: PosFloat
    switch: str = "sign"
    width: NonNeg = 0.0
    observer: ObserverSection | None = None
    eso: EsoSection | None = None

    @field_validator("kind")
    @classmethod
    def _kind(cls, v: str) -> str:
        if v not in LAWS:
            raise ValueError(f"must be one of {list(LAWS)}")
        return v

    @field_validator("switch")
    @classmethod
    def _switch(cls, v: str) -> str:
        if v not in SWITCHES:
            raise ValueError(f"must be one of {sorted(SWITCHES)}")
        return v

    @model_validator(mode="after")
    def _needs(self) -> LawSection:
        if self.switch != "sign" and self.width <= 0:
            raise _Bad("width", self.width, f"a width > 0 for switch = {self.switch!r} (Remark 11: "
                       "the sigmoid's boundary layer, e.g. law.width = 0.01)")
        if self.kind == "ad-dat" and self.observer is None:
            raise ValueError("law 'ad-dat' needs a [law.observer] table with A, C, K")
        if self.kind == "aa-dat" and self.eso is None:
            raise ValueError("law 'aa-dat' needs a [law.eso] table with beta1, beta2")
        return self


class TermSpec(_Model):
    kind: Literal["sin", "cos", "poly", "const"]
    dim: int = Field(0, ge=0)
    amp: Finite = 0.0
    omega: Finite = 0.0
    phase: Finite = 0.0
    coeffs: list[Finite] = []
    value: Finite = 0.0


class AgentSignal(_Model):
    id: int = Field(ge=1)
    terms: list[TermSpec]


class SignalsSection(_Model):
    dim: int = Field(1, ge=1)
    preset: Literal["eq48", "ugv", "random"] | None = None
    agent: list[AgentSignal] = []

    @model_validator(mode="after")
    def _one(self) -> SignalsSection:
        if self.preset is None and not self.agent:
            raise ValueError("give a preset ('eq48', 'ugv', 'random') or [[signals.agent]] tables")
        if self.preset == "random" and self.agent:
            raise ValueError("preset 'random' cannot be combined with [[signals.agent]] tables")
        return self


class InitSection(_Model):
    """Initial internal states z_i(0): uniform in [low, high] (the paper's [0, 1]), or explicit."""

    low: Finite = 0.0
    high: Finite = 1.0
    z: list[list[Finite]] | None = None
    positions: list[list[Finite]] | None = Field(
        None, description="formation: initial positions p_i(0) = z_i(0) + phi_i(0) + b_i"
    )


class FormationSection(_Model):
    offsets: list[list[Finite]] = Field(description="b_i (eq. 51c): one vector per agent")


Targets = Literal["all"] | list[int] | dict[str, int]
Param = float | list[float] | list[list[float]]


class InjectionSpec(_Model):
    """A disturbance (eq. 7) or FDIA signal (eq. 50, Assumption 3) on control channels."""

    kind: Literal["harmonic", "eq50", "bias", "step", "ramp", "decaying"]
    targets: Targets = "all"
    start: NonNeg = 0.0
    stop: float = math.inf
    # harmonic exosystem (eq. 7): xi0 per target (or one for all), A, C
    A: list[list[Finite]] | None = None
    C: list[list[Finite]] | None = None
    xi0: Param | None = None
    # FDIA families: per-target scalars or lists
    a: Param | None = None
    b: Param | None = None
    c: Param | None = None
    value: Param | None = None
    rise: Param | None = None
    amp: Param | None = None
    decay: Param | None = None
    omega: Param | None = None
    phase: Param | None = None

    @field_validator("xi0", "a", "b", "c", "value", "rise", "amp", "decay", "omega", "phase")
    @classmethod
    def _finite(cls, v: Param | None) -> Param | None:
        bad = [x for x in _flat(v) if not math.isfinite(x)]
        if bad:
            raise ValueError(f"finite numbers ({bad[0]} is not)")
        return v

    @model_validator(mode="after")
    def _signs(self) -> InjectionSpec:
        for name, ok, expected in _SIGNS:
            v = getattr(self, name)
            if v is not None and self.kind in _SIGN_KINDS[name] and not all(map(ok, _flat(v))):
                raise _Bad(name, v, expected)
        return self

    @model_validator(mode="after")
    def _window(self) -> InjectionSpec:
        if not self.stop > self.start:
            raise _Bad("stop", self.stop, f"a time after start ({self.start:g})")
        need = {
            "harmonic": ("A", "C", "xi0"),
            "eq50": ("a", "b", "c"),
            "bias": ("value",),
            "step": ("value",),
            "ramp": ("value", "rise"),
            "decaying": ("amp", "decay", "omega"),
        }[self.kind]
        missing = [f for f in need if getattr(self, f) is None]
        if missing:
            raise _Bad(missing[0], None, f"a value (injection kind {self.kind!r} needs "
                       f"{', '.join(missing)})")
        return self


def _flat(v: Param | None) -> list[float]:
    """The numbers of a scalar, per-target or per-target-vector parameter."""
    if v is None:
        return []
    if isinstance(v, (int, float)):
        return [float(v)]
    return [x for item in v for x in _flat(item)]


# parameters whose sign matters: a ramp rises over a positive time, and eq. 50's c and a
# decaying oscillation's decay must not grow without bound (Assumption 3: d bounded)
_SIGNS: tuple[tuple[str, Any, str], ...] = (
    ("rise", lambda x: x > 0, "a rise time > 0 s (the ramp reaches value after rise seconds)"),
    ("c", lambda x: x >= 0, "c >= 0 (exp(-c t) grows without bound for c < 0; Assumption 3)"),
    ("decay", lambda x: x >= 0, "decay >= 0 (exp(-decay t) grows without bound otherwise; "
                                "Assumption 3)"),
)
_SIGN_KINDS = {"rise": ("ramp",), "c": ("eq50",), "decay": ("decaying",)}


#: packet-level faults: enacted by the supervisor with nftables in per-process network
#: namespaces (`dat-mesh run --netns`); they need no cooperation from the agents
NET_KINDS = ("netloss", "netsplit", "netheal", "router_restart")


class EventSpec(_Model):
    t: NonNeg
    kind: Literal["leave", "crash", "freeze", "rejoin", "partition", "heal",
                  "netloss", "netsplit", "netheal", "router_restart"]
    agents: list[int] = Field(default_factory=list)
    state: Literal["preserved", "fresh"] = "preserved"
    #: netloss: the share of TCP packets to or from the agents that is lost, and when it ends
    percent: float | None = Field(None, gt=0, le=100, allow_inf_nan=False)
    until: float | None = Field(None, gt=0)
    #: netloss: only the packets between ``agents`` and these agents (default: all of theirs)
    peers: list[int] | None = None
    #: netsplit: "drop" (a blackhole on the switch; zenoh's lease ends the links) or "reject"
    #: (the cut-off agents' stacks answer TCP with resets: every link fails at once)
    cut: Literal["drop", "reject"] | None = None

    @model_validator(mode="after")
    def _fields_of_kind(self) -> EventSpec:
        k = self.kind
        if k == "netloss":
            if self.percent is None:
                raise ValueError("event 'netloss' needs percent (e.g. percent = 10)")
            if self.until is not None and not self.until > self.t:
                raise ValueError(f"netloss until ({self.until}) must be after t ({self.t})")
            if self.peers is not None and set(self.peers) & set(self.agents):
                raise ValueError(f"netloss peers {self.peers} overlap agents {self.agents}")
        elif self.percent is not None or self.until is not None or self.peers is not None:
            raise ValueError(f"percent, until and peers belong to 'netloss' events, not {k!r}")
        if self.cut is not None and k != "netsplit":
            raise ValueError(f"cut belongs to 'netsplit' events, not {k!r}")
        if k == "router_restart":
            if self.agents:
                raise ValueError("event 'router_restart' takes no agents (it restarts the router)")
        elif not self.agents:
            raise ValueError(f"event {k!r} needs agents (a non-empty list)")
        return self


class ExpectSection(_Model):
    tail: Annotated[tuple[NonNeg, NonNeg], Strict(False)] | None = None
    error_bound: PosFloat = 0.06
    verdict: Literal["track", "fail"] = "track"
    settle_tol: PosFloat = 0.1


class Scenario(_Model):
    name: str
    description: str = ""
    run: RunSection = RunSection()
    network: NetworkSection
    law: LawSection
    signals: SignalsSection
    init: InitSection = InitSection()
    formation: FormationSection | None = None
    injections: list[InjectionSpec] = []
    events: list[EventSpec] = []
    expect: ExpectSection = ExpectSection()

    @model_validator(mode="after")
    def _consistent(self) -> Scenario:
        """Everything that spans sections, every problem found (not the first only)."""
        bads = _cross_problems(self.network, self.run, self.law, self.signals, self.events,
                               self.injections, self.formation)
        if not bads:  # the hosts' checks read agent ids as valid
            bads += _host_problems(self)
        _raise_all(bads)
        return self

    @classmethod
    def load(cls, name_or_path: str | Path, **overrides: Any) -> Scenario:
        """A shipped scenario by name (``"fig4"``) or a TOML file, with overrides: dotted
        paths (``**{"law.alpha": 10}``, ``**{"events[1].t": 4.0}``) or tables as mappings
        (``law={"alpha": 10}``: the other fields of [law] stay). Raises ScenarioError."""
        sc = load_scenario(name_or_path)
        return with_overrides(sc, **overrides) if overrides else sc

    def replace(self, **overrides: Any) -> Scenario:
        """A copy with overrides, as :meth:`load` takes them; this one is left as it is."""
        return with_overrides(self, **overrides)

    # ---------------------------------------------------------------- derived objects
    def host_blocks(self) -> list[list[int]] | None:
        """Agent hosts: each host's agents (1-based, ascending), host 0 first; None when every
        agent is its own process (``run.hosts`` unset)."""
        return host_blocks(self.network.agents, self.run.hosts)

    @property
    def n_rounds(self) -> int:
        return int(round(self.run.duration / self.run.dt))

    def topology(self) -> Topology:
        return Topology.from_edges(self.network.agents, self.network.edges)

    def net_events(self) -> list[EventSpec]:
        """The packet-level events (:data:`NET_KINDS`); they need ``dat-mesh run --netns``."""
        return [ev for ev in self.events if ev.kind in NET_KINDS]

    def law_params(self) -> LawParams:
        law = self.law
        kw: dict[str, Any] = {}
        if law.observer is not None:
            kw.update(
                A=np.asarray(law.observer.A, float),
                C=np.asarray(law.observer.C, float),
                K=np.asarray(law.observer.K, float),
            )
        if law.eso is not None:
            kw.update(beta1=law.eso.beta1, beta2=law.eso.beta2)
        return LawParams(law.kind, law.alpha, law.gamma, law.switch, law.width, **kw)

    def reference_bank(self) -> sig.ReferenceBank:
        n, p = self.network.agents, self.signals.dim
        if self.signals.preset == "random":
            return sig.random_bank(n, p, self.run.seed)
        terms: list[list[sig.Term]] = [[] for _ in range(n)]
        if self.signals.preset is not None:
            preset = sig.REFERENCE_PRESETS[self.signals.preset](n)
            for i in range(min(n, len(preset))):
                terms[i] = list(preset[i])
        for a in self.signals.agent:
            terms[a.id - 1] = [
                sig.Term(t.kind, t.dim, t.amp if t.kind != "const" else t.value, t.omega,
                         t.phase, tuple(t.coeffs))
                for t in a.terms
            ]
        return sig.build_bank(terms, p)

    def offsets(self) -> np.ndarray:
        n, p = self.network.agents, self.signals.dim
        if self.formation is None:
            return np.zeros((n, p))
        return np.asarray(self.formation.offsets, float).reshape(n, p)


def _cross_problems(network: NetworkSection | None, run: RunSection | None,
                    law: LawSection | None, signals: SignalsSection | None,
                    events: Sequence[EventSpec | None],
                    injections: Sequence[InjectionSpec | None],
                    formation: FormationSection | None) -> list[_Bad]:
    """The problems that span sections (the graph, the agents an event, an injection or
    ``run.injectable`` names, the signals and offsets per agent, the observer), over the
    sections given; None for one that did not validate skips the checks that read it, so
    that a scenario with field errors still has its other problems reported with them."""
    bads: list[_Bad] = []
    n = network.agents if network is not None else None
    if network is not None:
        bads += _graph_problems(network.agents, network.edges)
        if signals is not None:
            bads += _signal_problems(network.agents, signals)
    if law is not None and law.observer is not None:
        bads += _observer_problems(law.observer)
    if n is None:
        return bads
    for e, ev in enumerate(events):
        if ev is None:
            continue
        bad = [a for a in ev.agents if not 1 <= a <= n]
        if bad:
            bads.append(_Bad(f"{at('events', e)}.agents", ev.agents, f"agent ids in 1..{n} "
                             f"(event at t = {ev.t:g} names {bad})"))
        bad = [a for a in ev.peers or [] if not 1 <= a <= n]
        if bad:
            bads.append(_Bad(f"{at('events', e)}.peers", ev.peers, f"agent ids in 1..{n}"))
        if ev.kind in ("netsplit", "netheal") and run is not None and run.clock != "real-time":
            bads.append(_Bad(
                f"{at('events', e)}.kind", ev.kind,
                "clock 'real-time' for a packet-level cut: a lock-step round waits for "
                "every scheduled neighbour, so a cut the schedule does not know would "
                "not be the simulator's partition (use 'partition' / 'heal' there)"))
    if run is not None and isinstance(run.injectable, list):
        bad = [a for a in run.injectable if not 1 <= a <= n]
        if bad:
            bads.append(_Bad("run.injectable", run.injectable, f"agent ids in 1..{n}"))
    for j, inj in enumerate(injections):
        if inj is not None and isinstance(inj.targets, list):
            bad = [a for a in inj.targets if not 1 <= a <= n]
            if bad:
                bads.append(_Bad(f"{at('injections', j)}.targets", inj.targets,
                                 f"agent ids in 1..{n} ({bad} are not agents)"))
    if formation is not None and len(formation.offsets) != n:
        bads.append(_Bad("formation.offsets", f"{len(formation.offsets)} rows",
                         f"one row per agent ({n})", shown=f"{len(formation.offsets)} rows"))
    return bads


def _graph_problems(n: int, edges: list[tuple[int, int]]) -> list[_Bad]:
    """Every edge joins two different agents of 1..n once, and the graph is connected (judged
    only when every edge is sound)."""
    seen: set[tuple[int, int]] = set()
    out = []
    for a, b in edges:
        shown = f"({a}, {b})"
        outside = [v for v in (a, b) if not 1 <= v <= n]
        if outside:
            out.append(_Bad("network.edges", (a, b), f"agent ids 1..{n}", shown=shown,
                            problem=f"names agent {outside[0]}, but the network has {n} agents"))
        elif a == b:
            out.append(_Bad("network.edges", (a, b), "an edge between two different agents",
                            shown=shown, problem="a self loop"))
        elif (min(a, b), max(a, b)) in seen:
            out.append(_Bad("network.edges", (a, b), "each edge once", shown=shown,
                            problem="listed twice"))
        seen.add((min(a, b), max(a, b)))
    if out:
        return out
    topo = Topology.from_edges(n, edges)
    if not topo.is_connected():
        comps = [_ids([i + 1 for i in c]) for c in topo.components()]
        out.append(_Bad("network.edges", comps, "a connected graph (add edges between components)",
                        shown="", problem=f"the graph is disconnected: components {', '.join(comps)}"))
    return out


def _ids(ids: list[int], most: int = 8) -> str:
    """``[1, 2, 3]`` -> ``"[1, 2, 3]"``; a long list is cut after ``most`` ids."""
    head = ", ".join(map(str, ids[:most]))
    return f"[{head}, ... ({len(ids)} agents)]" if len(ids) > most else f"[{head}]"


def _signal_problems(n: int, signals: SignalsSection) -> list[_Bad]:
    """Tables for agents that exist, each agent's table once, dimensions below signals.dim,
    and a reference for every agent: one nobody wrote would silently be 0 for all t."""
    p = signals.dim
    out = []
    first: dict[int, int] = {}
    for j, a in enumerate(signals.agent):
        where = at("signals.agent", j)
        if a.id > n:
            out.append(_Bad(f"{where}.id", a.id, f"an agent id in 1..{n}"))
        elif a.id in first:
            out.append(_Bad(f"{where}.id", a.id, f"one table per agent ({at('signals.agent', first[a.id])} "
                            f"is agent {a.id}'s too)"))
        first.setdefault(a.id, j)
        for m, t in enumerate(a.terms):
            if t.dim >= p:
                out.append(_Bad(f"{where}.terms[{m + 1}].dim", t.dim,
                                f"a dimension below signals.dim = {p}"))
    covered = set(first)
    if signals.preset == "random":
        covered = set(range(1, n + 1))
    elif signals.preset is not None:
        covered |= set(range(1, min(n, len(sig.REFERENCE_PRESETS[signals.preset](n))) + 1))
    missing = [i for i in range(1, n + 1) if i not in covered]
    if missing:
        given = f"preset {signals.preset!r} covers agents 1..{n - len(missing)}; " if (
            signals.preset is not None) else ""
        out.append(_Bad("signals.agent", f"no table for agents {_ids(missing)}",
                        "a reference for every agent: a [[signals.agent]] table with its id "
                        "(terms = [] for a zero reference) or a preset that covers it",
                        shown="", problem=f"{given}no [[signals.agent]] table for agents "
                        f"{_ids(missing)}, whose reference would be 0 for all t"))
    return out


def _observer_problems(obs: ObserverSection) -> list[_Bad]:
    A = np.asarray(obs.A, float)
    C = np.asarray(obs.C, float)
    K = np.asarray(obs.K, float)
    s = A.shape[0]
    if A.shape != (s, s) or C.shape != (1, s) or K.shape != (s,):
        return [_Bad("law.observer", f"A {A.shape}, C {C.shape}, K {K.shape}",
                     f"shapes ({s}, {s}), (1, {s}), ({s},)",
                     shown=f"shapes A {A.shape}, C {C.shape}, K {K.shape}")]
    if sig.observability_rank(A, C) < s:
        return [_Bad("law.observer.C", C.tolist(), "an observable pair (A, C) (Assumption 1)",
                     problem=f"(A, C) is not observable with A = {A.tolist()}")]
    return []


def _loc(loc: tuple) -> str:
    """``("injections", 0, "xi0")`` -> ``"injections[1].xi0"``: items of arrays counted from 1."""
    out = ""
    for part in loc:
        out += f"[{part + 1}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(root)"


def _field_loc(loc: tuple) -> tuple:
    """The part of a pydantic error location that names fields and items of the scenario:
    what follows (a union member's tag, a key of a mapping) is pydantic's, not the user's."""
    model: Any = Scenario
    out: list[Any] = []
    for part in loc:
        if isinstance(part, int):
            out.append(part)
            continue
        info = model.model_fields.get(part) if _is_model(model) else None
        if info is None:
            break
        out.append(part)
        model = _model_in(info.annotation)
    return tuple(out)


def _wanted(msg: str) -> str:
    """pydantic's "Input should be greater than 0" -> "a number greater than 0"."""
    msg = msg.removeprefix("Value error, ").removeprefix("Input should be ")
    if msg.startswith(("greater", "less")):
        msg = f"a number {msg}"
    return msg


def _one(err: Any, source: str | None) -> ScenarioError:
    """A ScenarioError for one pydantic error (not a _Bad)."""
    field = _loc(_field_loc(err["loc"]))
    value: Any = err.get("input")
    msg = _wanted(err["msg"])
    if err["type"] == "missing":
        return ScenarioError(field, None, f"a value (the field is required); {msg}", source,
                             shown="")
    if err["type"] == "extra_forbidden":
        return _unknown_field(err["loc"], value, source)
    if isinstance(value, dict):  # a table-level check: the message says what is wrong
        return ScenarioError(field, value, msg, source, shown="")
    return ScenarioError(field, value, msg, source)


def _from_bad(err: Any, bad: _Bad, source: str | None) -> ScenarioError:
    field = ".".join(p for p in (_loc(err["loc"]) if err["loc"] else "", bad.field) if p)
    return ScenarioError(field, bad.value, bad.expected, source, problem=bad.problem,
                         shown=bad.shown)


def _translate(e: ValidationError, source: str | None, data: Any) -> ScenarioError:
    """Every problem pydantic found, one ScenarioError each (several: ScenarioErrors).

    The failed members of a union (``1.0`` or ``[1.0, 2.0]``) are one problem of one field;
    a misspelt required field gives "missing" for the right name and "extra" for the wrong
    one, and the misspelling, what the user typed, stands for both."""
    groups: dict[tuple, list[Any]] = {}
    for err in e.errors():
        bad = (err.get("ctx") or {}).get("error")
        key = (err["loc"], id(bad)) if isinstance(bad, _Bad | _Bads) else _field_loc(err["loc"])
        groups.setdefault(key, []).append(err)
    suggested = set()
    for err in e.errors():
        if err["type"] == "extra_forbidden":
            hint = _suggestion(err["loc"])
            if hint is not None:
                suggested.add((*_field_loc(err["loc"][:-1]), hint))
    out: list[ScenarioError] = []
    for errs in groups.values():
        err = errs[0]
        bad = (err.get("ctx") or {}).get("error")
        if isinstance(bad, _Bads):
            out += [_from_bad(err, b, source) for b in bad.bads]
        elif isinstance(bad, _Bad):
            out.append(_from_bad(err, bad, source))
        elif err["type"] == "missing" and _field_loc(err["loc"]) in suggested:
            continue
        elif len(errs) > 1 and all(x["type"] not in ("missing", "extra_forbidden") for x in errs):
            wants = []
            for x in errs:
                m = _wanted(x["msg"])
                if m not in wants:
                    wants.append(m)
            first = _one(err, source)
            out.append(ScenarioError(first.field, first.value, " or ".join(wants), source))
        else:
            out.append(_one(err, source))
    if len(out) == 1:
        return out[0]
    return ScenarioErrors(out, source)


def _suggestion(loc: tuple) -> str | None:
    """The known field an unknown one at ``loc`` is closest to (``alpah`` -> ``alpha``)."""
    import difflib

    known = _fields_at(loc[:-1])
    lower = {k.lower(): k for k in known}  # "k" is close to "K"
    close = difflib.get_close_matches(str(loc[-1]).lower(), list(lower), n=1)
    return lower[close[0]] if close else None


def _unknown_field(loc: tuple, value: Any, source: str | None) -> ScenarioError:
    """``law.alpah`` -> "unknown field alpah (did you mean alpha?)"."""
    name = str(loc[-1])
    known = _fields_at(loc[:-1])
    close = _suggestion(loc)
    hint = f" (did you mean {close}?)" if close else ""
    parent = _field_loc(loc[:-1])
    table = ("the top level" if not parent else f"[[{_loc(parent[:-1])}]]"
             if isinstance(parent[-1], int) else f"[{_loc(parent)}]")
    expected = f"one of the fields of {table}: {', '.join(known)}" if known else "no such field"
    return ScenarioError(_loc(loc), value, expected, source,
                         problem=f"unknown field {name}{hint}")


def _fields_at(loc: tuple) -> list[str]:
    """The field names of the scenario model found at ``loc`` (list indices skipped)."""
    model: Any = Scenario
    for part in loc:
        if isinstance(part, int):
            continue
        info = model.model_fields.get(part) if _is_model(model) else None
        model = _model_in(info.annotation) if info is not None else None
        if model is None:
            return []
    return list(model.model_fields) if _is_model(model) else []


def _is_model(tp: Any) -> bool:
    return isinstance(tp, type) and issubclass(tp, BaseModel)


def _model_in(tp: Any) -> Any:
    """The model class inside an annotation such as ``X``, ``X | None`` or ``list[X]``."""
    import typing

    if _is_model(tp):
        return tp
    for arg in typing.get_args(tp):
        found = _model_in(arg)
        if found is not None:
            return found
    return None


def parse_scenario(data: dict[str, Any], source: str | None = None) -> Scenario:
    try:
        return Scenario.model_validate(data)
    except ValidationError as e:
        err = _translate(e, source, data)
        raise _with_cross_problems(err, e, data, source) from e


def _section(model: type[BaseModel], raw: Any) -> Any:
    """``raw`` validated as ``model``, or None where it is not."""
    try:
        return model.model_validate(raw)
    except ValidationError:
        return None


def _items(model: type[BaseModel], raw: Any) -> list[Any]:
    return [_section(model, x) for x in raw] if isinstance(raw, list) else []


def _with_cross_problems(err: ScenarioError, e: ValidationError, data: Any,
                         source: str | None) -> ScenarioError:
    """Field errors stop pydantic before the checks across sections: those are run here over
    the sections that are sound on their own, so that one report names a bad field and a bad
    event target alike (not the second only once the first is fixed)."""
    if not isinstance(data, dict) or any(x["loc"] == () for x in e.errors()):
        return err  # not a table, or the checks across sections ran and are in ``err``
    raw_run = data.get("run", {})
    bads = _cross_problems(_section(NetworkSection, data.get("network")),
                           _section(RunSection, raw_run) if isinstance(raw_run, dict) else None,
                           _section(LawSection, data.get("law")),
                           _section(SignalsSection, data.get("signals")),
                           _items(EventSpec, data.get("events", [])),
                           _items(InjectionSpec, data.get("injections", [])),
                           _section(FormationSection, data["formation"])
                           if data.get("formation") is not None else None)
    have = list(err.errors) if isinstance(err, ScenarioErrors) else [err]
    named = {x.field for x in have}
    more = [_from_bad({"loc": ()}, b, source) for b in bads if b.field not in named]
    return ScenarioErrors(have + more, source) if more else err


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file, given by path or by the name of a shipped
    scenario (``fig4``: :func:`dat_mesh.spec.catalog.resolve`)."""
    from dat_mesh.spec.catalog import resolve

    path = resolve(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ScenarioError("file", str(path), f"a readable file ({e.strerror})") from e
    return loads_scenario(text, source=str(path))


def loads_scenario(text: str, source: str | None = None) -> Scenario:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError("toml", source or "<text>", f"valid TOML ({e})") from e
    return parse_scenario(data, source)


def parse_value(text: str) -> Any:
    """A ``--set`` value: JSON (``5``, ``"tanh"``, ``[1, 2]``, ``{"t": 1.5}``), else TOML (an
    inline table ``{t = 1.5, kind = "leave"}``, ``[{t = 1.5}]``, ``'tanh'``), else the text
    itself as a string (``tanh``)."""
    import json

    try:
        return json.loads(text)
    except json.JSONDecodeError:
        pass
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_set(items: list[str] | None) -> dict[str, Any]:
    """``["run.duration=5", "law.switch=tanh", "events[1].t=4.5"]`` -> overrides (values by
    :func:`parse_value`; paths as :func:`with_overrides` reads them)."""
    out: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise ScenarioError("--set", item, "KEY=VALUE, e.g. run.duration=5")
        k, v = item.split("=", 1)
        out[k.strip()] = parse_value(v.strip())
    return out


_STEP = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)$")


def parse_path(dotted: str) -> list[str | int]:
    """``"events[2].t"`` -> ``["events", 1, "t"]`` (items counted from 1, stored from 0)."""
    out: list[str | int] = []
    for step in dotted.split("."):
        if step.isdigit() and out:
            name = _loc(tuple(out))
            raise ScenarioError(dotted, step, f"an item of the array in brackets, counted from 1: "
                                f"{name}[{int(step) + 1}] is item {int(step) + 1}",
                                problem=f"{step!r} is no field name")
        m = _STEP.match(step)
        if m is None:
            raise ScenarioError(dotted, step, "a path of field names, an array's items "
                                "counted from 1 in brackets (e.g. events[1].t)",
                                problem=f"{step!r} is no field name")
        out.append(m.group(1))
        for idx in re.findall(r"\[(\d+)\]", m.group(2)):
            if int(idx) < 1:
                raise ScenarioError(dotted, step, "items counted from 1 (events[1] is the first)")
            out.append(int(idx) - 1)
    return out


def _merge(into: dict[str, Any], change: dict[str, Any]) -> None:
    """Mappings merge field by field into tables; anything else replaces."""
    for k, v in change.items():
        if isinstance(v, dict) and isinstance(into.get(k), dict):
            _merge(into[k], v)
        else:
            into[k] = v


def _plain(v: Any) -> Any:
    """numpy scalars and arrays as Python numbers and lists (a sweep's ``np.linspace`` values
    are overrides like any other; strict validation takes no ``np.int64`` for an int)."""
    if isinstance(v, np.ndarray | np.generic):
        return v.tolist()
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    return v


def _apply(data: dict[str, Any], dotted: str, value: Any) -> None:
    """Set (or merge, for a mapping into a table) ``value`` at the path ``dotted``."""
    value = _plain(value)
    path = parse_path(dotted)
    cur: Any = data
    for i, step in enumerate(path):
        parent = _loc(tuple(path[:i]))
        if isinstance(step, int):
            if step >= len(cur):
                raise ScenarioError(dotted, value, f"an item that exists: {parent} has {len(cur)} "
                                    f"(give the whole array to add one, e.g. --set '{parent}=[...]')")
        elif isinstance(cur, list):
            raise ScenarioError(dotted, value, f"an item of the array {parent} in brackets, "
                                f"counted from 1 (e.g. {parent}[1].{step})",
                                problem=f"{parent} is an array")
        elif not isinstance(cur, dict):
            raise ScenarioError(dotted, value, f"a path into the scenario ({parent} is not a table)")
        if i == len(path) - 1:
            if isinstance(value, dict) and isinstance(cur[step] if isinstance(step, int)
                                                      else cur.get(step), dict):
                _merge(cur[step], value)
            else:
                cur[step] = value
            return
        if isinstance(step, str) and cur.get(step) is None:
            cur[step] = {}  # an optional table not in the file (validation judges the name)
        cur = cur[step]


def with_overrides(sc: Scenario, **changes: Any) -> Scenario:
    """A copy with overrides: dotted paths with items counted from 1 (``{"law.kind": "dat",
    "run.duration": 5, "events[1].t": 4.5}``); a mapping merges into a table (``law={"alpha":
    10}`` keeps the rest of [law]); anything else replaces. Every problem of the result is
    reported at once (ScenarioError)."""
    data = sc.model_dump()
    for dotted, v in changes.items():
        _apply(data, dotted, v)
    return parse_scenario(data, source=f"{sc.name} (overridden)")


__all__ = ["Scenario", "load_scenario", "loads_scenario", "parse_scenario", "with_overrides",
           "DatMeshError"]


def dumps_toml(sc: Scenario) -> str:
    """The scenario as TOML text that :func:`loads_scenario` reads back to an equal scenario
    (for scenarios built in code, e.g. the benchmarks' large graphs, given to processes)."""
    data = sc.model_dump(exclude_none=True)
    out: list[str] = []

    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int | float):
            return repr(v)
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list | tuple):
            return "[" + ", ".join(val(x) for x in v) + "]"
        raise TypeError(f"cannot write {type(v).__name__} as TOML")

    def table(name: str, d: dict, header: str) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)
                   and not (isinstance(v, list) and v and all(isinstance(x, dict) for x in v))}
        if header:
            out.append(f"\n{header}")
        out.extend(f"{k} = {val(v)}" for k, v in scalars.items())
        for k, v in d.items():
            if isinstance(v, dict):
                table(f"{name}{k}.", v, f"[{name}{k}]")
            elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
                for item in v:
                    table(f"{name}{k}.", item, f"[[{name}{k}]]")

    table("", data, "")
    return "\n".join(out) + "\n"


def host_blocks(n: int, hosts: int | list[list[int]] | None) -> list[list[int]] | None:
    """``run.hosts`` resolved: H contiguous blocks of near-equal size (the first n % H one
    larger), or the explicit lists sorted; None when unset."""
    if hosts is None:
        return None
    if isinstance(hosts, int):
        h = min(hosts, n)
        base, extra = divmod(n, h)
        out, a = [], 1
        for b in range(h):
            size = base + (b < extra)
            out.append(list(range(a, a + size)))
            a += size
        return out
    return [sorted(ids) for ids in hosts]


def _host_problems(sc: Scenario) -> list[_Bad]:
    """``run.hosts``: blocks that partition the agents, and a crash or freeze (a signal to a
    process) naming whole hosts, since it takes the host's whole block; in real time, no
    membership events (the hosts' real-time ticker, :mod:`dat_mesh.engine.block_realtime`,
    carries none yet). Hosts are numbered from 0, as their identities (``host-0``) are."""
    hosts = sc.run.hosts
    if hosts is None:
        return []
    n = sc.network.agents
    if isinstance(hosts, int) and hosts > n:
        return [_Bad("run.hosts", hosts, f"at most one host per agent ({n} agents)")]
    if sc.run.clock == "real-time" and sc.events:
        return [_Bad("events", f"{len(sc.events)} events", "none with run.hosts in real time: "
                     "agent hosts tick in real time without leave, rejoin, crash, freeze or "
                     "partition (leave run.hosts unset for a real-time membership drill, or "
                     "run it lock-step)", shown=f"{len(sc.events)} events")]
    out = []
    if isinstance(hosts, list):
        seen: dict[int, int] = {}
        for h, ids in enumerate(hosts):
            where = f"run.hosts (host {h})"
            if not ids:
                out.append(_Bad(where, ids, "at least one agent per host"))
            for a in ids:
                if not 1 <= a <= n:
                    out.append(_Bad(where, ids, f"agent ids in 1..{n}"))
                    break
                if a in seen:
                    out.append(_Bad(where, ids, f"each agent in one host (agent {a} is also in "
                                    f"host {seen[a]})"))
                    break
                seen[a] = h
        missing = [a for a in range(1, n + 1) if a not in seen]
        if missing and not out:
            out.append(_Bad("run.hosts", f"{len(hosts)} hosts", f"every agent in a host (missing "
                            f"{missing[:10]})", shown=f"{len(hosts)} hosts"))
    if out:
        return out
    blocks = host_blocks(n, hosts) or []
    host_of = {a: h for h, ids in enumerate(blocks) for a in ids}
    killed: set[int] = set()
    for e, ev in enumerate(sc.events):
        if ev.kind == "rejoin" and killed & set(ev.agents):
            out.append(_Bad(f"{at('events', e)}.agents", ev.agents,
                            f"agents whose host is still running (agents "
                            f"{sorted(killed & set(ev.agents))} went with their host's crash or "
                            "freeze; a host does not come back)"))
        if ev.kind not in ("crash", "freeze"):
            continue
        killed.update(ev.agents)
        for h in sorted({host_of[a] for a in ev.agents}):
            whole = set(blocks[h])
            if not whole <= set(ev.agents):
                out.append(_Bad(f"{at('events', e)}.agents", ev.agents,
                                f"every agent of host {h} ({_span(blocks[h])}): a {ev.kind} acts on "
                                f"the host process and takes its whole block (leave and rejoin act "
                                f"on one agent)"))
    return out


def _span(ids: list[int]) -> str:
    return f"agents {ids[0]}-{ids[-1]}" if ids == list(range(ids[0], ids[-1] + 1)) else f"agents {ids}"
