"""The command lines of a run's children: what each process is told when it starts.

One place for how an agent, an agent host, the injector or the router of a ``--netns`` run is
started: its module, the scenario, the run id and endpoint, its own identity only (restored
for it from the run's secrets, which it deletes once read), where its record goes, the user's
zenoh file and the scenario overrides. The supervisor decides *when* to start a child; this
module says *how*.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from dat_mesh.protocol import identity as ident
from dat_mesh.protocol.identity import INJECTOR, ROUTER

if TYPE_CHECKING:
    from dat_mesh.net.netns import Hosts
    from dat_mesh.net.security import RunCredentials


@dataclass
class Launch:
    """A run's children's command lines. ``endpoint`` is set once the router is up."""

    scenario_path: Path
    run_id: str
    mode: str
    out: Path
    seg_dir: Path
    zenoh_config: str | None = None
    overrides: dict[str, object] = field(default_factory=dict)
    creds: RunCredentials | None = None
    #: the run's own credentials' secrets, held in memory (None: the user's, left on disk)
    secrets: dict[str, dict[str, bytes]] | None = None
    hosts: Hosts | None = None  # netns.Hosts of a --netns run
    endpoint: str = ""

    def agent(self, a: int, extra: list[str] | None = None) -> list[str]:
        argv = [*self.where(f"agent{a}"), sys.executable, "-m", "agents",
                "--scenario", str(self.scenario_path),
                "--id", str(a), "--run", self.run_id, "--connect", self.endpoint,
                "--mode", self.mode, "--checkpoint-dir", str(self.out / "state")]
        return argv + self._common(ident.agent(a)) + (extra or [])

    def host(self, h: int) -> list[str]:
        """An agent host: the block of host h in one process, with its own identity."""
        argv = [*self.where(f"host{h}"), sys.executable, "-m", "agents",
                "--scenario", str(self.scenario_path),
                "--host", str(h), "--run", self.run_id, "--connect", self.endpoint,
                "--mode", self.mode]
        return argv + self._common(ident.host(h))

    def injector(self) -> list[str]:
        argv = [*self.where("injector"), sys.executable, "-m", "injector",
                "--scenario", str(self.scenario_path),
                "--run", self.run_id, "--connect", self.endpoint, "--mode", self.mode]
        return argv + self._common(INJECTOR)

    def router(self, host: str, port: int, lease_ms: int) -> list[str]:
        """--netns: the router as a process on the hub, listening on the bridge address."""
        argv = [*self.where("router"), sys.executable, "-m", "dat_mesh.cli.main", "router",
                "--host", host, "--port", str(port), "--lease-ms", str(lease_ms),
                *self.security(ROUTER)]
        if self.zenoh_config:
            argv += ["--zenoh-config", self.zenoh_config]
        return argv

    def where(self, host: str) -> list[str]:
        """The words in front of a child's command: ``ip netns exec NS`` in a --netns run."""
        return [] if self.hosts is None else self.hosts.prefix(host)

    def security(self, who: str) -> list[str]:
        if self.creds is None:
            return ["--insecure"]  # the run left no creds to spawn with unless insecure
        if self.secrets is None:  # the user's credentials (--creds): theirs to keep
            return ["--identity", str(self.creds.root / who)]
        # this run's own: the identity's secrets go back on disk for the process about to
        # start, which deletes them once it has read them
        self.creds.restore(who, self.secrets)
        return ["--identity", str(self.creds.root / who), "--consume-identity"]

    def _common(self, who: str) -> list[str]:
        """Options every child gets: its own identity directory only (or --insecure), where
        its record goes, the user's zenoh file, the scenario overrides."""
        args = self.security(who) + ["--segments", str(self.seg_dir)]
        if self.zenoh_config:
            args += ["--zenoh-config", self.zenoh_config]
        if self.hosts is not None and self.mode == "peer":
            # --netns: peers dial each other on the bridge, not on their own loopback
            args += ["--listen", f"{'tcp' if self.creds is None else 'tls'}/0.0.0.0:0"]
        for k, v in self.overrides.items():
            args += ["--set", f"{k}={json.dumps(v)}"]
        return args
