"""Network namespaces as hosts on a private LAN, and packet-level faults between them.

:class:`Hosts` builds a hub namespace holding a bridge (``SUBNET.1/24``) and one namespace per
named host, joined to the bridge by a veth pair with ``eth0`` at ``SUBNET.(10 + k)``. The
subnet exists only inside these namespaces (nothing is added to the root namespace), so no
packet of a run leaves them. On exit every process still inside is killed by PID and every
namespace is deleted (their veth ends go with them).

Faults are nftables rules on the switch: the hub's bridge (table ``bridge datmesh``), one
set of base chains per fault on the bridge's forward, input and output hooks, each fault added
and removed in one ``nft`` transaction. A packet is dropped on the wire, as a lossy cable or a
cut would lose it: the sender sees no local error (an output-hook drop in the sender's own
namespace returns EPERM to its socket, which no real network does), and both directions of a
cut start at the same instant (a cut applied host by host leaves a window where one side still
hears the other: for the sign-based laws that asymmetry shifts the sum of the states by about
alpha times its length).

- :meth:`Hosts.add_loss`: ``percent`` % of the TCP packets to or from the chosen hosts are
  lost (once per packet, even between two chosen hosts), or only those between two sets;
- :meth:`Hosts.add_split`: every IP packet between two sets is dropped (ARP still passes,
  so the heal is immediate);
- :meth:`Hosts.remove` / :meth:`Hosts.heal`: undo one fault, or every split involving hosts.

Needs Linux, root, ``ip`` (iproute2) and, for faults, ``nft``; :func:`why_not` says which is
missing.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import shutil
import signal
import subprocess
import sys
import uuid
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

SUBNET = "10.213.7"  # /24, private to the namespaces of a Hosts
HUB = "hub"
CLONE_NEWNET = 0x40000000
TABLE = "datmesh"
HOOKS = ("forward", "input", "output")  # bridge hooks: host to host, to the hub, from the hub


def _run(argv: Sequence[str], check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(list(argv), capture_output=True, text=True, timeout=20)
    if check and r.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)}: {r.stderr.strip() or r.returncode}")
    return r


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    """``ip ARGS`` (iproute2), raising with its stderr when ``check`` and it fails."""
    return _run(["ip", *args], check)


def why_not(nft: bool = True) -> str | None:
    """Why this machine cannot build :class:`Hosts` (or, with ``nft``, inject faults), or None.

    Probes by doing: a namespace, a bridge and a veth pair in it, and an nftables table.
    """
    if not sys.platform.startswith("linux"):
        return "network namespaces are Linux only"
    if os.geteuid() != 0:
        return "creating network namespaces needs root"
    if shutil.which("ip") is None:
        return "the `ip` command (iproute2) is not installed"
    if nft and shutil.which("nft") is None:
        return "the `nft` command is not installed (apt-get install nftables)"
    probe = f"dmprobe{uuid.uuid4().hex[:8]}"
    try:
        r = ip("netns", "add", probe, check=False)
        if r.returncode != 0:
            return f"`ip netns add` fails here: {r.stderr.strip()}"
        r = ip("-n", probe, "link", "add", "br0", "type", "bridge", check=False)
        if r.returncode != 0:
            return f"no bridge support in a namespace: {r.stderr.strip()}"
        r = ip("-n", probe, "link", "add", "va", "type", "veth", "peer", "name", "vb", check=False)
        if r.returncode != 0:
            return f"no veth support: {r.stderr.strip()}"
        if nft:
            r = _run(["ip", "netns", "exec", probe, "nft", "add", "table", "inet", TABLE],
                     check=False)
            if r.returncode != 0:
                return f"nftables does not work in a namespace: {r.stderr.strip()}"
    finally:
        ip("netns", "del", probe, check=False)
    return None


@dataclass(frozen=True)
class Fault:
    """One fault as installed: its name (its chains are ``<name>_<hook>``) and its hosts."""

    name: str
    kind: str  # "loss" or "split"
    hosts: frozenset[str]  # the hosts it concerns (the cut-off side of a split), for heal
    where: tuple[str, ...] = (HUB,)  # namespaces holding its chains
    family: str = "bridge"  # bridge (the hub's switch) or inet (a host's own stack)
    hooks: tuple[str, ...] = ()


class Hosts:
    """Namespaces as hosts on one private LAN; all of them (and their links) deleted on exit.

    ``hub`` holds the bridge at ``SUBNET.1``; host k (k = 0, 1, ...) of ``names`` is the
    namespace ``<tag>-<name>`` with ``eth0`` at ``SUBNET.(10 + k)``.
    """

    def __init__(self, names: Sequence[str], subnet: str = SUBNET) -> None:
        if HUB in names or len(set(names)) != len(names) or len(names) > 240:
            raise ValueError(f"host names must be distinct, at most 240, not {HUB!r}: {names}")
        self.tag = f"dm{uuid.uuid4().hex[:8]}"  # unique per Hosts
        self.names = list(names)
        self.subnet = subnet
        self.created: list[str] = []
        self.faults: dict[str, Fault] = {}
        self._n = 0

    # ------------------------------------------------------------ addressing
    def ns(self, name: str) -> str:
        return f"{self.tag}-{name}"

    def addr(self, name: str) -> str:
        """The IPv4 address of host ``name`` on the LAN (the hub's is the bridge's)."""
        if name == HUB:
            return f"{self.subnet}.1"
        return f"{self.subnet}.{10 + self.names.index(name)}"

    def prefix(self, name: str) -> list[str]:
        """The words that run a command inside host ``name`` (``router`` lives on the hub)."""
        return ["ip", "netns", "exec", self.ns(HUB if name == "router" else name)]

    def everyone(self) -> list[str]:
        return [HUB, *self.names]

    # ------------------------------------------------------------ life cycle
    def _add(self, name: str) -> str:
        ns = self.ns(name)
        ip("netns", "add", ns)
        self.created.append(ns)
        ip("-n", ns, "link", "set", "lo", "up")
        return ns

    def __enter__(self) -> Hosts:
        try:
            hub = self._add(HUB)
            ip("-n", hub, "link", "add", "br0", "type", "bridge", "forward_delay", "0")
            ip("-n", hub, "addr", "add", f"{self.addr(HUB)}/24", "dev", "br0")
            ip("-n", hub, "link", "set", "br0", "up")
            for k, name in enumerate(self.names):
                ns = self._add(name)
                port = f"p{k}"
                ip("-n", hub, "link", "add", port, "type", "veth", "peer", "name", "eth0",
                   "netns", ns)
                ip("-n", hub, "link", "set", port, "master", "br0", "up")
                ip("-n", ns, "addr", "add", f"{self.addr(name)}/24", "dev", "eth0")
                ip("-n", ns, "link", "set", "eth0", "up")
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        # a namespace with a process in it outlives `ip netns del`: end what runs in ours first
        me = os.getpid()
        for ns in self.created:
            for pid in ip("netns", "pids", ns, check=False).stdout.split():
                with contextlib.suppress(ProcessLookupError, ValueError):
                    if int(pid) != me:
                        os.kill(int(pid), signal.SIGKILL)
        for ns in reversed(self.created):
            ip("netns", "del", ns, check=False)  # takes its veth ends (and their peers) along
        left = set(ip("netns", "list", check=False).stdout.split()) & set(self.created)
        self.created = []
        self.faults = {}
        if left:
            raise RuntimeError(f"namespaces left behind: {sorted(left)}")

    @contextlib.contextmanager
    def entered(self, name: str) -> Iterator[None]:
        """Move the calling thread into host ``name``'s network namespace, and back after.

        Threads started meanwhile (zenoh's) inherit the namespace, so a session opened inside
        reaches the LAN. Leave before ``__exit__``: it kills every process found inside.
        """
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        home = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
        target = os.open(f"/run/netns/{self.ns(name)}", os.O_RDONLY)
        try:
            if libc.setns(target, CLONE_NEWNET) != 0:
                raise OSError(ctypes.get_errno(), f"setns into {self.ns(name)}")
            try:
                yield
            finally:
                if libc.setns(home, CLONE_NEWNET) != 0:
                    raise OSError(ctypes.get_errno(), "setns back to the original namespace")
        finally:
            os.close(target)
            os.close(home)

    # ------------------------------------------------------------ faults
    def _install(self, kind: str, rules: list[str], concerns: set[str]) -> str:
        """One fault = three base chains of the hub's bridge table (forward: host to host;
        input / output: to and from the hub's own processes) holding the same ``rules``,
        added in one ``nft -f`` transaction: the switch drops both directions from the same
        instant, and the fault is in place whole or not at all."""
        self._n += 1
        name = f"{kind}{self._n}"
        lines = [f"add table bridge {TABLE}"]
        for hook in HOOKS:
            chain = f"{name}_{hook}"
            lines.append(f"add chain bridge {TABLE} {chain} {{ type filter hook {hook} "
                         "priority 0 ; policy accept ; }")
            lines += [f"add rule bridge {TABLE} {chain} {rule}" for rule in rules]
        script = "\n".join(lines) + "\n"
        r = subprocess.run([*self.prefix(HUB), "nft", "-f", "-"], input=script,
                           capture_output=True, text=True, timeout=20)
        if r.returncode != 0:
            raise RuntimeError(f"nft in {self.ns(HUB)}: {r.stderr.strip()}\n{script}")
        self.faults[name] = Fault(name, kind, frozenset(concerns), hooks=HOOKS)
        return name

    def _install_inet(self, hosts: list[str], chains: dict[str, list[str]],
                      concerns: set[str]) -> str:
        """A split kept in the cut-off hosts' own stacks (table ``inet datmesh``): chains on
        the input and output hooks, one ``nft -f`` transaction per host."""
        self._n += 1
        name = f"split{self._n}"
        self.faults[name] = Fault(name, "split", frozenset(concerns), tuple(hosts), "inet",
                                  tuple(chains))
        for h in hosts:
            lines = [f"add table inet {TABLE}"]
            for hook, rules in chains.items():
                lines.append(f"add chain inet {TABLE} {name}_{hook} {{ type filter hook {hook} "
                             "priority 0 ; policy accept ; }")
                lines += [f"add rule inet {TABLE} {name}_{hook} {rule}" for rule in rules]
            script = "\n".join(lines) + "\n"
            r = subprocess.run([*self.prefix(h), "nft", "-f", "-"], input=script,
                               capture_output=True, text=True, timeout=20)
            if r.returncode != 0:
                raise RuntimeError(f"nft in {self.ns(h)}: {r.stderr.strip()}\n{script}")
        return name

    def _check(self, hosts: Sequence[str]) -> list[str]:
        bad = [h for h in hosts if h not in self.everyone()]
        if bad or not hosts:
            raise ValueError(f"hosts {list(hosts)}: expected some of {self.everyone()}")
        return list(hosts)

    def _set(self, hosts: Sequence[str]) -> str:
        return "{ " + ", ".join(self.addr(h) for h in hosts) + " }"

    def add_loss(self, hosts: Sequence[str], percent: float,
                 peers: Sequence[str] | None = None) -> str:
        """Lose ``percent`` % of the TCP packets to or from ``hosts`` (each packet once, even
        between two of them), or with ``peers`` only those between the two sets. Returns the
        fault's name for :meth:`remove`."""
        hosts = self._check(hosts)
        if not 0 < percent <= 100:
            raise ValueError(f"percent must be in (0, 100], not {percent}")
        share = int(round(percent * 100))  # in 1/10000; numgen's values are 0..9999
        drop = ("ip protocol tcp drop" if share >= 10000 else
                f"ip protocol tcp numgen random mod 10000 < {share} drop")
        a = self._set(hosts)
        if peers is None:
            rules = [f"ip saddr {a} {drop}", f"ip saddr != {a} ip daddr {a} {drop}"]
            return self._install("loss", rules, set(hosts))
        peers = self._check(peers)
        if set(hosts) & set(peers):
            raise ValueError(f"the two sets of a loss overlap: {sorted(set(hosts) & set(peers))}")
        b = self._set(peers)
        rules = [f"ip saddr {a} ip daddr {b} {drop}", f"ip saddr {b} ip daddr {a} {drop}"]
        return self._install("loss", rules, set(hosts) | set(peers))

    def add_split(self, side: Sequence[str], other: Sequence[str] | None = None,
                  reject: bool = False) -> str:
        """Cut ``side`` off from ``other`` (default: every other host, the hub included);
        ARP still passes, so a heal works at once. Returns the fault's name.

        ``reject=False``: the switch drops every IP packet between the sets (a blackhole:
        TCP notices nothing, zenoh's lease ends the links). ``reject=True``: the cut-off
        hosts' own stacks answer TCP with a reset, in both directions (as a firewall's
        reject does), so every link across the cut fails at once.
        """
        side = self._check(side)
        other = self._check(other if other is not None else
                            [h for h in self.everyone() if h not in side])
        if set(side) & set(other):
            raise ValueError(f"a split needs two disjoint sets: {side} | {other}")
        a, b = self._set(side), self._set(other)
        if not reject:
            return self._install("split", [f"ip saddr {a} ip daddr {b} drop",
                                           f"ip saddr {b} ip daddr {a} drop"], set(side))
        reset = "ip protocol tcp reject with tcp reset"
        rst = "tcp flags & rst == rst accept"  # the resets themselves cross our own hooks
        return self._install_inet(side, {
            "input": [rst, f"ip saddr {b} {reset}", f"ip saddr {b} drop"],
            "output": [rst, f"ip daddr {b} {reset}", f"ip daddr {b} drop"]}, set(side))

    def remove(self, fault: str) -> None:
        """Undo one fault: delete its chains, in one transaction."""
        f = self.faults.pop(fault)
        script = "".join(f"delete chain {f.family} {TABLE} {f.name}_{hook}\n" for hook in f.hooks)
        for h in f.where:
            subprocess.run([*self.prefix(h), "nft", "-f", "-"], input=script, capture_output=True,
                           text=True, timeout=20)

    def heal(self, hosts: Sequence[str] | None = None) -> list[str]:
        """Remove every split whose cut-off side includes one of ``hosts`` (all: None)."""
        gone = [n for n, f in self.faults.items() if f.kind == "split"
                and (hosts is None or f.hosts & set(hosts))]
        for n in gone:
            self.remove(n)
        return gone

    def ruleset(self, name: str) -> str:
        """``nft list ruleset`` of host ``name`` (the faults are on the hub's)."""
        return _run([*self.prefix(name), "nft", "list", "ruleset"], check=False).stdout
