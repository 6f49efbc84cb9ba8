"""Network-level attacks on live runs of real processes: the intrusion drill (secure default
against --insecure) and a fuzz campaign of 100,000 payloads into a live run."""

from __future__ import annotations

import json
import random
import signal
import subprocess
import time
from collections import Counter

import msgpack
import psutil
import pytest

from dat_mesh.errors import WireError
from dat_mesh.procs.rogue import FAMILIES, bare, mutate, strike_at
from dat_mesh.protocol import wire
from dat_mesh.protocol.auth import load_keyring
from tests.conftest import ROOT
from tests.netutil import cli_argv, run_cli, scenario_path, summary

pytestmark = [pytest.mark.network, pytest.mark.slow]


def test_intrude_drill_secure_holds_and_insecure_shows_the_damage(tmp_path, watch):
    out = tmp_path / "intrude"
    r = run_cli("drill", "intrude", scenario_path("fig4_ad_dat"), "--duration", "1.5", "--out",
                str(out), "--quiet", "--json", "--check", watch=watch, timeout=400)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((out / "intrude.json").read_text())
    sec, ins = res["runs"]["secure"], res["runs"]["insecure"]
    # secure: every family was tried by both rogues, and nothing of it took hold
    for who in ("outsider", "insider"):
        rep = sec["rogues"][who]
        assert rep["connected"] is False or set(rep["sent"]) == set(FAMILIES), (who, rep)
    assert sec["max_abs_diff_x"] == 0.0 and res["secure_held"], sec
    # the insider's forgeries are named from the evidence, each by the identity it holds
    # (agent 3): sealed estimates, telemetry and status its process never sent, other values
    # for its rounds, its flood; none changed what the agents computed, so the verdict is the
    # evidence's pass
    named = {(d["sender"], d["reason"]) for d in sec["detected"]}
    assert {("agent-3", "forged"), ("agent-3", "flood")} <= named, named
    forged_keys = {d["key"].rsplit("/", 2)[-2] for d in sec["detected"] if d["reason"] == "forged"}
    assert {"est", "tel", "status"} <= forged_keys, sec["detected"]
    assert {d["sender"] for d in sec["detected"] if d["reason"] in ("forged", "claim", "flood",
                                                                      "equivocation")} == {"agent-3"}
    assert set(sec["equivocation"]) <= {"agent-3"}, sec["equivocation"]
    assert sec["verdict"] == "pass" and sec["reasons"] == [], sec
    assert sec["rounds"] == sec["horizon"], sec  # no forged stop ended it, no stall
    # the outsider is refused at the link (mutual TLS); the insider's authenticated garbage
    # is dropped by the decoders and its replays from the earlier run fail authentication
    assert sec["rogues"]["outsider"]["connected"] is False
    assert sec["rogues"]["outsider"]["listening"] is True  # refused by a router that was there
    assert sec["rogues"]["insider"]["connected"] is True
    assert sec["agent_drops"].get("auth", 0) > 0, sec["agent_drops"]
    assert sec["agent_drops"].get("undecodable", 0) > 0, sec["agent_drops"]
    assert not any(d["applied"] for d in sec["detected"]), sec["detected"]
    # insecure: the same attacks change the run, and the verdict says so
    assert ins["verdict"] == "fail" and ins["reasons"], ins
    # (the report says when each family struck, when its bursts went out, how many rounds the
    # rogue missed at most and how far it saw the run: what a missing family needs explained)
    out_rep = {k: v for k, v in ins["rogues"]["outsider"].items() if k != "identity"}
    assert set(out_rep["sent"]) == set(FAMILIES), (ins["rounds"], out_rep)
    # each family struck at its place in the schedule, no earlier (where it was in time is
    # the drill's figure, not the test's)
    for run in (sec, ins):
        for rep in run["rogues"].values():
            for fam, (k, *_) in rep.get("struck", {}).items():
                # as the rogue compares (0.55 * 1500 is 825.0000000000001 in floats)
                assert k / run["horizon"] >= strike_at(fam, res["clock"]), (fam, k, rep["struck"])


# real time as in tests/net/test_netfault.py: a step a loaded machine keeps, a smooth switch, and a
# bound that judges the network rather than the scheduler of a shared machine: under two CPU
# burners the secure run's tail, with the attackers' traffic beside it, was 0.38-1.07 (the
# warm-up 0.27-0.33); what the attack could do is checked below by what was applied
RT = ["--set", 'run.clock="real-time"', "--set", "run.dt=0.005", "--set", 'law.switch="tanh"',
      "--set", "law.width=0.05", "--set", "expect.error_bound=1.5",
      "--set", "expect.tail=[2.0, 3.0]"]


@pytest.mark.realtime
def test_intrude_drill_in_real_time_secure_passes_as_without_the_attack(tmp_path, watch):
    """The same attack families against a real-time run: the secure run reaches its horizon
    and passes, as the unattacked warm-up does, nothing hostile reached the agents; the
    insecure run is stopped early by a forged command and fails."""
    for attempt in range(2):
        out = tmp_path / f"intrude-rt-{attempt}"
        r = run_cli("drill", "intrude", scenario_path("fig4_ad_dat"), "--duration", "3", *RT,
                    "--out", str(out), "--quiet", "--json", "--check", watch=watch, timeout=400)
        assert r.returncode in (0, 1), r.stderr[-3000:]
        res = json.loads((out / "intrude.json").read_text())
        warm, sec, ins = (res["runs"][k] for k in ("warm-up", "secure", "insecure"))
        # the warm-up is the control, with no attack: when it fails, the machine could not
        # keep real time (a shared machine under load), and the drill is run once more
        if warm["verdict"] == "pass":
            break
        print(f"attempt {attempt + 1}: the unattacked warm-up failed "
              f"(tail {warm['tail_max_error']:.3f}), the machine starved it")
    assert r.returncode == 0, r.stderr[-3000:]
    assert res["clock"] == "real-time" and res["secure_held"], res
    print(f"\ntail error: warm-up {warm['tail_max_error']:.3f}, secure {sec['tail_max_error']:.3f},"
          f" insecure {ins['tail_max_error']:.3f} (bound {sec['error_bound']})")
    # the insider is named; what it sent changed nothing the agents computed: the secure run
    # passes as the warm-up does
    assert warm["verdict"] == sec["verdict"] == "pass", (warm["reasons"], sec["reasons"])
    assert set(sec["equivocation"]) <= {"agent-3"}, sec["equivocation"]
    assert "agent-3" in {d["sender"] for d in sec["detected"]}, sec["detected"]
    assert sec["rounds"] == sec["horizon"]
    assert set(sec["rogues"]["insider"]["sent"]) == set(FAMILIES), sec["rogues"]["insider"]
    assert sec["agent_drops"].get("auth", 0) > 0 and sec["agent_drops"].get("undecodable", 0) > 0
    assert not any(d["applied"] for d in sec["detected"]), sec["detected"]
    assert ins["verdict"] == "fail" and any("did not send" in x for x in ins["reasons"]), ins


def _expected_reason(payload: bytes, agent: int, dim: int) -> str | None:
    try:
        wire.decode_estimate(payload, key_agent=agent, dim=dim)
    except WireError as e:
        return e.reason
    return None


def _fuzz_payloads(seeds: list[bytes], n: int, agent: int, dim: int) -> tuple[list[bytes], Counter]:
    """n payloads mutated from real estimates, each one the decoder must refuse, with the
    reason it must give (the receiver's own decoder is the oracle of what it counts)."""
    rng = random.Random(11)
    out: list[bytes] = []
    reasons: Counter = Counter()
    while len(out) < n:
        p = mutate(rng, rng.choice(seeds))
        why = _expected_reason(p, agent, dim)
        if why is not None:
            out.append(p)
            reasons[why] += 1
    return out, reasons


def test_fuzz_100k_payloads_into_a_live_run_none_applied_all_counted(tmp_path, watch):
    """An insider with agent 3's identity seals 100,000 mutated estimates on est/3: every
    neighbour of agent 3 counts each under the reason its decoder gives, applies none, does not
    crash and does not grow; the run still equals the simulator."""
    import zenoh

    from dat_mesh.net.zconf import agent_config
    from tests.conftest import scenario

    sc = scenario("fig4_ad_dat")
    nbrs = [j + 1 for j in sc.topology().neighbours(2)]
    out = tmp_path / "fuzz"
    # the insider's copy of agent 3's identity: the run's credentials made beforehand (a run
    # that makes its own holds every secret in memory and hands each to its process only)
    creds = tmp_path / "creds"
    r = run_cli("creds", scenario_path("fig4_ad_dat"), "--run-id", "fuzz", "--out", str(creds),
                watch=watch)
    assert r.returncode == 0, r.stderr[-3000:]
    # A lock-step run's wall time is its rounds over the machine's speed, so a fixed horizon
    # either ends before the fuzz is counted (12 s of rounds did, once the run got faster) or
    # wastes minutes. 60 s at h = 2 ms (30,000 rounds) outlasts the fuzz on any machine; it
    # is interrupted once the last of the fuzz is counted, and judged on the rounds it ran.
    # (The sign law chatters more at 2 ms: the simulator's tail is 0.071, so the bound is 0.1.)
    proc = subprocess.Popen(cli_argv("run", scenario_path("fig4_ad_dat"), "--duration", "60",
                                     "--set", "run.dt=0.002", "--set", "expect.error_bound=0.1",
                                     "--out", str(out), "--quiet", "--run-id", "fuzz",
                                     "--creds", str(creds)),
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    session = None
    try:
        deadline = time.monotonic() + 120
        while not (out / "run.json").exists():
            assert time.monotonic() < deadline and proc.poll() is None, proc.stderr.read()[-3000:]
            time.sleep(0.2)
        info = json.loads((out / "run.json").read_text())
        kr = load_keyring(creds / "agent-3", "fuzz")
        key = "dat/fuzz/est/3"
        kr.set_recipients(key, [f"agent-{a}" for a in nbrs])
        from dat_mesh.net.security import Identity

        # the insider holds agent 3's certificate too: mutual TLS lets it in, the ACL lets it
        # put est/3 only
        session = zenoh.open(agent_config(info["endpoint"], "client",
                                          identity=Identity(creds / "agent-3").check()))
        seeds: list[bytes] = []

        def seed(sample) -> None:  # a neighbour's real estimate, as agent 3 would send it
            if len(seeds) < 200:
                m = msgpack.unpackb(bare(sample.payload.to_bytes()))
                seeds.append(msgpack.packb({**m, "sender": 3}))

        # agent 3's identity may receive its neighbours' estimates (not its own)
        sub = session.declare_subscriber(f"dat/fuzz/est/{nbrs[0]}", seed)
        while len(seeds) < 50:
            assert time.monotonic() < deadline and proc.poll() is None, "no estimates seen"
            time.sleep(0.1)
        sub.undeclare()
        payloads, expected = _fuzz_payloads(list(seeds), 100_000, 3, sc.signals.dim)
        agents = {int(p.cmdline()[p.cmdline().index("--id") + 1]): p
                  for p in psutil.Process(proc.pid).children(recursive=True)
                  if "agents" in p.cmdline() and "--id" in p.cmdline()}
        watch.scan()
        rss0 = {a: agents[a].memory_info().rss for a in nbrs}
        pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        # paced, 100 every 10 ms: a flood is another test's business. Bursts of 1,000 every
        # 50 ms, beside two CPU burners, once lost 14 % of the fuzz on its way to agent 1
        # (zenoh stops reading a link whose delivery thread falls behind), with the run going on
        for i in range(0, len(payloads), 100):
            for p in payloads[i:i + 100]:
                pub.put(kr.seal(key, p))
            time.sleep(0.01)
            if i % 10_000 == 0:
                assert proc.poll() is None, "the run ended before the fuzz did"
        assert proc.poll() is None, "the run ended before the fuzz did"
        time.sleep(2.0)  # let the last ones be counted
        assert proc.poll() is None, "the run ended before the last of the fuzz was counted"
        rss1 = {a: agents[a].memory_info().rss for a in nbrs}
        proc.send_signal(signal.SIGINT)  # Ctrl-C: the run stops, writes its record, judges it
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 130, err[-3000:]
    finally:
        if session is not None:
            session.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    s = summary(out)
    for a in nbrs:
        got = s["drops"][str(a)]
        for reason, n in expected.items():
            assert got.get(reason, 0) == n, (a, reason, got, dict(expected))
        assert (rss1[a] - rss0[a]) / 2**20 < 10, (a, rss0[a], rss1[a])
    # the rounds it ran equal the simulator's, and it says it was stopped, not that it failed
    assert s["interrupted"] and s["verdict"] == "interrupted", s["verdict_reasons"]
    assert s["rounds"] > 1000 and s["simulator"]["max_abs_diff_x"] == 0.0
    assert not s["intrusions"] or {i["sender"] for i in s["intrusions"]} == {"agent-3"}
    assert sum(expected.values()) == 100_000


EQUIVOCATE_RUN = """
import json, sys
from pathlib import Path
from dat_mesh.cli.intrude import _rogue
from dat_mesh.procs.supervisor import RunOptions, run_networked

path, out, duration = sys.argv[1], Path(sys.argv[2]), float(sys.argv[3])
insider = _rogue("insider", "--identity", "{creds}/agent-3", families=("equivocate",))
run_networked(RunOptions(scenario_path=Path(path), out=out, progress=False, run_id="equivocate",
                         overrides={"run.duration": duration}, companions=[insider]))
"""


def test_an_insiders_equivocation_is_named_in_the_verdict(tmp_path, watch):
    """A compromised agent 3 (its genuine identity and keys) sends estimates of its own for
    rounds ahead, so its real ones arrive as second, different values: the receivers took the
    forged ones first, and the evidence (two sealed values for one round, in the receivers'
    records) names agent 3, and no other agent, and fails the verdict: agents computed with
    the forged values."""
    import sys

    from tests.conftest import scenario

    out = tmp_path / "equivocate"
    proc = subprocess.Popen([sys.executable, "-c", EQUIVOCATE_RUN, scenario_path("fig4_ad_dat"),
                             str(out), "1.5"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        _, err = proc.communicate(timeout=400)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        watch.scan()
    assert proc.returncode == 0, err[-3000:]
    s = summary(out)
    rogue = json.loads((out / "insider.json").read_text())
    assert rogue["connected"] and rogue["sent"].get("equivocate", 0) > 0, rogue
    nbrs = {f"agent-{j + 1}" for j in scenario("fig4_ad_dat").topology().neighbours(2)}
    eq = [i for i in s["intrusions"] if i["reason"] == "equivocation"]
    assert {i["sender"] for i in eq} == {"agent-3"}, eq
    (item,) = eq
    assert item["applied"] and item["receivers"] and set(item["receivers"]) <= nbrs, item
    caught = [int(r.removeprefix("agent-")) for r in item["receivers"]]
    assert all(s["drops"][str(a)].get("equivocation", 0) > 0 for a in caught), s["drops"]
    assert any(r.startswith("agent-3 sent two different estimates") for r in s["verdict_reasons"])
    assert s["verdict"] == "fail" and s["marked"] is True
    assert s["rounds"] == s["rounds_completed"] == round(s["duration"] / s["dt"])  # no stall
