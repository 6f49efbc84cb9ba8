"""The multi-host deployment (Dockerfile, docker-compose.yml), checked without a Docker engine.

- the compose file validates against the Compose Specification's JSON Schema;
- its topology is the scenario's (one service per agent, the injector, one run id, one router);
- every project service's command is accepted by the real parser of the program it runs;
- the router is the official one (``eclipse/zenoh``, zenohd) started with the configuration
  ``dat-mesh creds`` writes for the router identity (``-c /identity/zenohd.json5``);
- it is secure: a one-shot `creds` service generates the run's credentials, every other service
  mounts only its own identity, read-only, and speaks mutual TLS to the router;
- the same topology runs as local processes: the credentials, the router (no zenohd here: that
  configuration file loaded by zenoh's own ``Config.from_file``, the parser zenohd uses, into a
  router-mode session), six agents and the injector started by hand, and the supervisor
  attaching to them - equal to the simulator.

The drill helpers here are shared with ``tests/net/test_netns.py`` (the same drill across network
namespaces).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import signal
import subprocess
import sys
import time
import tomllib
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path

import pytest
import yaml

from dat_mesh.net.zconf import free_port, tcp_endpoint
from dat_mesh.procs.child import die_with_parent
from dat_mesh.protocol.keyexpr import RunKeys
from dat_mesh.spec.scenario import load_scenario
from tests.conftest import ROOT, SCENARIOS

COMPOSE = ROOT / "docker-compose.yml"
DOCKERFILE = ROOT / "Dockerfile"
# CI clones the repository next to `shared/`, which holds the Compose Specification schema.
SCHEMA = Path(__file__).resolve().parents[3] / "shared" / "schemas" / "compose-spec.json"
DURATION = 1.0  # seconds of the drill (1000 lock-step rounds)
ZENOH_IMAGE = "eclipse/zenoh:1.10.2"  # the zenoh version of eclipse-zenoh in pyproject.toml


# ------------------------------------------------------------------ the compose file as data
def load_compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def image_entrypoint() -> list[str]:
    """The Dockerfile's ENTRYPOINT (exec form)."""
    m = re.search(r"^ENTRYPOINT\s+(\[.*\])\s*$", DOCKERFILE.read_text(), re.M)
    assert m, "the Dockerfile has no exec-form ENTRYPOINT"
    return json.loads(m.group(1))


def _words(v: str | list[str] | None) -> list[str]:
    if v is None:
        return []
    return shlex.split(v) if isinstance(v, str) else [str(w) for w in v]


def project_services(compose: dict) -> dict[str, dict]:
    """The services built from the project's Dockerfile."""
    return {n: s for n, s in compose["services"].items() if "build" in s}


def zenohd_config_path(compose: dict) -> str:
    """The configuration file the router service starts zenohd with (``-c FILE``)."""
    svc = compose["services"]["router"]
    assert svc.get("image") == ZENOH_IMAGE and "build" not in svc, svc
    words = _words(svc.get("command"))
    assert len(words) == 2 and words[0] in ("-c", "--config"), f"router command: {words}"
    return words[1]


def service_argv(svc: dict) -> list[str]:
    """What the container runs: its entrypoint (or the image's) followed by its command."""
    entry = _words(svc["entrypoint"]) if "entrypoint" in svc else image_entrypoint()
    return entry + _words(svc.get("command"))


def _parsers() -> dict[str, Callable[[], argparse.ArgumentParser]]:
    import agents.__main__
    import dat_mesh.cli.main
    import injector.__main__

    return {"dat-mesh": dat_mesh.cli.main.build_parser,
            "dat-mesh-agent": agents.__main__.build_parser,
            "dat-mesh-injector": injector.__main__.build_parser}


# the module behind each console script, to run it as `python -m MODULE` without the image
MODULES = {"dat-mesh": "dat_mesh.cli.main", "dat-mesh-agent": "agents", "dat-mesh-injector": "injector"}


def parse_service(name: str, argv: Sequence[str]) -> argparse.Namespace:
    prog, *args = argv
    parsers = _parsers()
    assert prog in parsers, f"service {name} runs {prog!r}, not one of {sorted(parsers)}"
    try:
        return parsers[prog]().parse_args(args)
    except SystemExit as e:
        pytest.fail(f"service {name}: {prog} rejects {shlex.join(args)} (exit {e.code})")


def host_path(container_path: str) -> Path:
    """A /scenarios/... path of a container -> the file in ./scenarios it is mounted from."""
    assert container_path.startswith("/scenarios/"), container_path
    return SCENARIOS / container_path.removeprefix("/scenarios/")


def _flag(words: Sequence[str], flag: str) -> str | None:
    return next((words[i + 1] for i, w in enumerate(words[:-1]) if w == flag), None)


def router_listen(compose: dict) -> str:
    """Where the router listens: the `creds` service writes it into zenohd's configuration."""
    words = service_argv(compose["services"]["creds"])
    listen = _flag(words, "--router-listen")
    assert listen is not None, f"the creds service sets no --router-listen: {words}"
    return listen


def router_listen_port(compose: dict) -> int:
    listen = router_listen(compose)
    assert listen.startswith("tls/0.0.0.0:"), "in its container the router listens on 0.0.0.0"
    port = listen.rsplit(":", 1)[1]
    assert port.isdigit(), listen
    return int(port)


def identity_mount(svc: dict) -> str | None:
    """The identity directory (a sub-path of the `creds` volume) a service mounts read-only
    at /identity, or None."""
    for v in svc.get("volumes", []):
        if isinstance(v, dict) and v.get("target") == "/identity":
            assert v["type"] == "volume" and v["source"] == "creds" and v["read_only"] is True, v
            return v["volume"]["subpath"]
    return None


# ------------------------------------------------------------------ processes of a drill
class Procs:
    """The processes of one drill, each logging to its own file; every one ended by PID.

    Children die with the test process (PR_SET_PDEATHSIG) and have their own process group,
    so a Ctrl-C reaches pytest only and the ``finally`` of the test stops them.
    """

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        logs.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}

    def __enter__(self) -> Procs:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()

    def start(self, name: str, argv: Sequence[str]) -> subprocess.Popen:
        with (self.logs / f"{name}.log").open("wb") as log:
            p = subprocess.Popen(list(argv), stdin=subprocess.DEVNULL, stdout=log,
                                 stderr=subprocess.STDOUT, cwd=self.logs,
                                 env={**os.environ, "PYTHONUNBUFFERED": "1"},
                                 preexec_fn=die_with_parent)
        self.procs[name] = p
        return p

    def text(self, name: str) -> str:
        try:
            return (self.logs / f"{name}.log").read_text(errors="replace")
        except OSError:
            return ""

    def report(self, lines: int = 12) -> str:
        out = []
        for name, p in self.procs.items():
            tail = "\n    ".join(self.text(name).splitlines()[-lines:])
            out.append(f"--- {name} (pid {p.pid}, exit {p.poll()}):\n    {tail}")
        return "\n".join(out)

    def failed(self, names: Sequence[str]) -> list[str]:
        """Those of ``names`` that exited with a non-zero code."""
        return [n for n in names if self.procs[n].poll() not in (None, 0)]

    def wait_for_text(self, name: str, text: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while text not in self.text(name):
            if self.procs[name].poll() is not None:
                pytest.fail(f"{name} exited with {self.procs[name].returncode} before "
                            f"printing {text!r}\n{self.report()}")
            if time.monotonic() > deadline:
                pytest.fail(f"{name} did not print {text!r} within {timeout:g} s\n{self.report()}")
            time.sleep(0.1)

    def wait(self, name: str, timeout: float, watch: Sequence[str] = ()) -> int:
        """Exit code of ``name``; fails early when one of ``watch`` dies with an error."""
        deadline = time.monotonic() + timeout
        p = self.procs[name]
        while p.poll() is None:
            dead = self.failed(watch)
            if dead:
                pytest.fail(f"{', '.join(dead)} died while waiting for {name}\n{self.report()}")
            if time.monotonic() > deadline:
                pytest.fail(f"{name} still running after {timeout:g} s\n{self.report()}")
            time.sleep(0.1)
        return p.returncode

    def stop_all(self, grace: float = 5.0) -> None:
        """SIGTERM to every live process, SIGKILL to those still there after ``grace``."""
        live = [p for p in self.procs.values() if p.poll() is None]
        for p in live:
            try:
                os.kill(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + grace
        while any(p.poll() is None for p in live) and time.monotonic() < deadline:
            time.sleep(0.05)
        for p in live:
            if p.poll() is None:
                try:
                    os.kill(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait(timeout=10)


# a client of the router that waits until `want` liveliness tokens match `key`, then exits 0:
# the supervisor is started only then, so its 30 s liveliness timeout is not spent on the
# agents' start-up (several seconds for 8 Python processes on a loaded 2-core machine)
WAIT_LIVE = """
import sys, time
from pathlib import Path
import zenoh
from dat_mesh.net.security import Identity
from dat_mesh.net.zconf import agent_config

endpoint, key, want, limit = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
identity = Identity(Path(sys.argv[5]))  # the supervisor's: it may see every token
deadline = time.monotonic() + limit
session = zenoh.open(agent_config(endpoint, "client", identity=identity))
try:
    while True:
        replies = session.liveliness().get(key, timeout=2.0)
        live = sorted({str(r.ok.key_expr) for r in replies if r.ok is not None})
        if len(live) >= want or time.monotonic() > deadline:
            print(f"{len(live)} of {want} live:", *live, flush=True)
            sys.exit(0 if len(live) >= want else 1)
        time.sleep(0.2)
finally:
    session.close()
"""


# zenohd's stand-in (there is no zenohd here): the router's configuration file, as the creds
# service wrote it, read by zenoh's own parser into a session (its mode, router, is in the
# file); it runs until SIGTERM, as `zenohd -c FILE` does
ZENOHD = """
import signal, sys, threading
import zenoh

config = zenoh.Config.from_file(sys.argv[1])
session = zenoh.open(config)
try:
    print("zenohd stand-in: router listening on", config.get_json("listen/endpoints"), flush=True)
    done = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: done.set())
    while not done.wait(0.5):
        pass
finally:
    session.close()
"""


def router_command(compose: dict, creds: Path) -> list[str]:
    """The router service as a local process: its configuration file (the one the container
    mounts at /identity, i.e. CREDS/router/) loaded into a router session."""
    path = zenohd_config_path(compose)
    assert path.startswith("/identity/"), path
    assert identity_mount(compose["services"]["router"]) == "router"
    return [sys.executable, "-c", ZENOHD, str(creds / "router" / path.removeprefix("/identity/"))]


def local_commands(compose: dict, *, endpoint: str, run_id: str, out: Path, creds: Path,
                   router_host: str, router_port: int,
                   duration: float = DURATION) -> dict[str, list[str]]:
    """Each project service's command as a local process: ``python -m MODULE`` with the
    router endpoint, the scenarios folder, the run id, the run directory and the credentials
    directory of this test (a service's /identity is its sub-directory of ``creds``)."""
    compose_ep = f"tls/router:{router_listen_port(compose)}"
    cmds = {}
    for name, svc in project_services(compose).items():
        prog, *args = service_argv(svc)
        local: list[str] = []
        for i, w in enumerate(args):
            prev = args[i - 1] if i else ""
            if prev in ("--run", "--run-id"):
                w = run_id
            elif prev == "--out":
                w = str(creds if name == "creds" else out)
            elif w == compose_ep:
                w = endpoint
            elif w == "/identity":
                w = str(creds / str(identity_mount(svc)))
            elif w.startswith("/scenarios/"):
                w = str(host_path(w))
            elif prev == "--router-listen":
                w = tcp_endpoint(router_port, router_host, "tls")
            local.append(w)
        if name == "creds":
            local += ["--host", router_host]  # the certificates must name the router's address
        elif prog == "dat-mesh":
            local += ["--duration", str(duration), "--quiet"]
        else:
            local += ["--set", f"run.duration={duration}"]
        cmds[name] = [sys.executable, "-m", MODULES[prog], *local]
    cmds["router"] = router_command(compose, creds)
    return cmds


def run_drill(procs: Procs, compose: dict, *, router_host: str, router_port: int, out: Path,
              where: Callable[[str], list[str]] = lambda name: [],
              budget: float = 200.0) -> dict:
    """Router, agents and injector, then the attaching supervisor; returns summary.json.

    ``where(service)`` prefixes a command, e.g. ``ip netns exec NS`` to run it on another
    host; "router" is the router and "watch" the liveliness check (run beside the supervisor).
    """
    t0 = time.monotonic()
    endpoint = tcp_endpoint(router_port, router_host, "tls")
    run_id = f"compose-{uuid.uuid4().hex[:8]}"
    creds = out.parent / f"{out.name}-creds"
    cmds = local_commands(compose, endpoint=endpoint, run_id=run_id, out=out, creds=creds,
                          router_host=router_host, router_port=router_port)
    sc = load_scenario(host_path(next(w for w in service_argv(compose["services"]["supervisor"])
                                      if w.startswith("/scenarios/"))))
    others = [n for n in cmds if n not in ("supervisor", "creds", "router")]

    def left() -> float:
        return max(1.0, budget - (time.monotonic() - t0))

    procs.start("creds", cmds["creds"])  # one-shot, on the host that runs the drill
    assert procs.wait("creds", timeout=min(60.0, left())) == 0, procs.report()
    procs.start("router", where("router") + cmds["router"])
    procs.wait_for_text("router", "router listening on", timeout=min(40.0, left()))
    for n in others:
        procs.start(n, where(n) + cmds[n])
    want = sc.network.agents + (1 if sc.injections else 0)
    procs.start("watch", where("supervisor") + [sys.executable, "-c", WAIT_LIVE, endpoint,
                                                 RunKeys(run_id).alive_all(), str(want),
                                                 str(min(75.0, left())),
                                                 str(creds / "supervisor")])
    rc = procs.wait("watch", timeout=min(90.0, left()), watch=[*others, "router"])
    assert rc == 0, f"agents and injector not live\n{procs.report()}"
    t_live = time.monotonic() - t0
    procs.start("supervisor", where("supervisor") + cmds["supervisor"])
    rc = procs.wait("supervisor", timeout=min(120.0, left()), watch=[*others, "router"])
    assert rc == 0, f"supervisor exit {rc}\n{procs.report()}"
    t_run = time.monotonic() - t0
    # the supervisor's `stop` ends the agents and the injector: the deployment ends by itself
    for n in others:
        rc = procs.wait(n, timeout=min(20.0, left()))
        assert rc == 0, f"{n} exit {rc}\n{procs.report()}"
    print(f"\ndrill {run_id}: all live after {t_live:.1f} s, supervisor done after {t_run:.1f} s, "
          f"all exited after {time.monotonic() - t0:.1f} s")
    s = json.loads((out / "summary.json").read_text())
    assert s["run_id"] == run_id and s["endpoint"] == endpoint
    return s


def assert_equals_simulator(s: dict, duration: float = DURATION) -> None:
    assert "converged" in s and "verdict" in s, sorted(s)
    assert s["mode"] == "run" and s["clock"] == "lock-step" and not s["interrupted"]
    assert s["rounds"] == round(duration / s["dt"]), s["rounds"]
    assert s["failures"] == [], s["failures"]
    assert s["simulator"]["compared_rows"] == s["rounds"] * len(s["per_agent"])
    assert s["simulator"]["max_abs_diff_x"] <= 1e-9, s["simulator"]


# ------------------------------------------------------------------ tests
def test_compose_file_validates_against_the_compose_schema():
    if not SCHEMA.is_file():
        pytest.skip(f"the Compose JSON Schema is not at {SCHEMA} (shared/ beside the repository)")
    import jsonschema

    schema = json.loads(SCHEMA.read_text())
    jsonschema.Draft7Validator.check_schema(schema)
    errors = sorted(jsonschema.Draft7Validator(schema).iter_errors(load_compose()),
                    key=lambda e: list(e.absolute_path))
    assert not errors, "\n".join(f"{'/'.join(map(str, e.absolute_path))}: {e.message}"
                                 for e in errors)


def test_compose_topology_is_the_scenarios():
    compose = load_compose()
    services = compose["services"]
    port = router_listen_port(compose)

    projects = project_services(compose)
    assert set(services) - set(projects) == {"router"}, "every other service is the project's"
    zenohd_config_path(compose)  # the official router, with the configuration creds writes
    parsed = {n: parse_service(n, service_argv(s)) for n, s in projects.items()}
    sup = parsed["supervisor"]
    assert sup.command == "run" and sup.attach and sup.router == f"tls/router:{port}"
    sc = load_scenario(host_path(sup.scenario))
    agents = {n: a for n, a in parsed.items() if service_argv(projects[n])[0] == "dat-mesh-agent"}
    assert sorted(a.id for a in agents.values()) == list(range(1, sc.network.agents + 1))
    assert all(n == f"agent{a.id}" for n, a in agents.items())
    assert ("injector" in parsed) == bool(sc.injections)
    for n, a in parsed.items():
        if n in ("supervisor", "creds"):
            continue
        assert a.scenario == sup.scenario, n  # one scenario ...
        assert a.run == sup.run_id, n  # ... one run id ...
        assert a.connect == sup.router, n  # ... one router
        assert a.mode == "client", f"{n}: a peer would listen on an address others cannot reach"
    assert sup.mode == "client"

    for n, s in projects.items():
        assert s["build"] == "." and s.get("image") == projects["supervisor"].get("image"), n
        if n != "creds":
            assert "./scenarios:/scenarios:ro" in s["volumes"], n
            assert "router" in s["depends_on"], n
    assert sup.out.startswith("/results/")
    assert "results:/results" in projects["supervisor"]["volumes"]
    assert "results" in compose["volumes"]


def test_the_router_image_is_the_zenoh_the_project_speaks():
    """zenohd and zenoh-python must agree on the protocol: the image's version is the one
    pyproject.toml pins (1.10.x) and the one installed here."""
    from importlib import metadata

    tag = ZENOH_IMAGE.split(":")[1]
    (pin,) = [d for d in tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
              ["dependencies"] if d.startswith("eclipse-zenoh")]
    assert re.fullmatch(r"eclipse-zenoh>=1\.10,<1\.11", pin) and tag.startswith("1.10.")
    assert metadata.version("eclipse-zenoh").startswith("1.10.")


def test_compose_is_secure_with_generated_credentials():
    compose = load_compose()
    services = compose["services"]
    cr = parse_service("creds", service_argv(services["creds"]))
    sup = parse_service("supervisor", service_argv(services["supervisor"]))
    assert cr.command == "creds" and cr.run_id == sup.run_id and cr.scenario == sup.scenario
    assert "router" in cr.host, "the certificates must be valid for the router's host name"
    assert "creds:/creds" in services["creds"]["volumes"] and "creds" in compose["volumes"]
    expected = {"router": "router", "supervisor": "supervisor", "injector": "injector",
                **{f"agent{i}": f"agent-{i}" for i in range(1, 7)}}
    for name, svc in services.items():
        if name == "creds":
            continue
        # each mounts its own identity, read-only, and nothing else of the credentials
        assert identity_mount(svc) == expected[name], name
        others = [v for v in svc.get("volumes", []) if "creds" in str(v) and v is not None
                  and not (isinstance(v, dict) and v.get("target") == "/identity")]
        assert not others, f"{name} mounts more of the credentials: {others}"
        assert services[name]["depends_on"]["creds"]["condition"] == \
            "service_completed_successfully", name
        if name == "router":  # zenohd: its TLS and ACL are in the file of its identity
            assert zenohd_config_path(compose) == "/identity/zenohd.json5"
            continue
        a = parse_service(name, service_argv(svc))
        assert a.identity == "/identity" and not a.insecure, name
        if name != "supervisor":
            assert a.connect.startswith("tls/router:"), name


@pytest.mark.parametrize("name", sorted(project_services(load_compose())))
def test_service_command_exists_in_the_cli(name):
    svc = load_compose()["services"][name]
    argv = service_argv(svc)
    a = parse_service(name, argv)
    paths = [w for w in argv if w.startswith("/scenarios/")]
    assert paths, f"service {name} names no scenario"
    for p in paths:
        assert host_path(p).is_file(), f"{name}: {p} is not in ./scenarios"
        load_scenario(host_path(p))
    assert getattr(a, "scenario", None) in paths


def test_dockerfile_builds_the_project_image():
    text = DOCKERFILE.read_text()
    assert re.search(r"^FROM python:3\.11-slim\b", text, re.M)
    assert image_entrypoint() == ["dat-mesh"]
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    for name, svc in project_services(load_compose()).items():
        assert service_argv(svc)[0] in scripts, name
    assert set(MODULES) == set(scripts)
    for line in re.findall(r"^COPY\s+(?!--)(.+)$", text, re.M):
        *sources, _dest = line.split()
        for src in sources:
            if not any(c in src for c in "*?["):  # wildcards may match nothing (README.m[d])
                assert (ROOT / src).exists(), f"COPY {src}: not in the repository"


@pytest.mark.network
@pytest.mark.timeout(240)
def test_compose_topology_as_local_processes(tmp_path):
    compose = load_compose()
    with Procs(tmp_path / "logs") as procs:
        s = run_drill(procs, compose, router_host="127.0.0.1", router_port=free_port(),
                      out=tmp_path / "run")
    assert_equals_simulator(s)
    # the compose run is the secure one: mutual TLS through the router, deny-by-default ACL,
    # the supervisor holding the identities `dat-mesh creds` made, not its own
    assert s["security"]["mode"] == "mtls-acl" and s["security"]["link"] == "tls"
    assert s["security"]["access_control"] == "deny-by-default"
    assert s["security"]["generated"] is False
