"""Insiders against the verdict, as real processes: a rogue holding agent 3's identity (or the
``inject`` one) attacks a live lock-step Fig. 4 run, and the verdict is the evidence's, with
the forger named. In process, the same checks from real journals: tests/results/test_evidence.py."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import ROOT
from tests.netutil import scenario_path, summary

pytestmark = [pytest.mark.network, pytest.mark.slow]

ATTACK_RUN = """
import json, sys
from pathlib import Path
from dat_mesh.cli.intrude import _rogue
from dat_mesh.errors import RuntimeFailure
from dat_mesh.procs.supervisor import RunOptions, run_networked

path, out, who, families, overrides = (sys.argv[1], Path(sys.argv[2]), sys.argv[3],
                                       tuple(sys.argv[4].split(",")), json.loads(sys.argv[5]))
rogue = _rogue("insider", "--identity", "{creds}/" + who, families=families)
try:
    run_networked(RunOptions(scenario_path=Path(path), out=out, progress=False, run_id="attack",
                             overrides=overrides, companions=[rogue]))
except RuntimeFailure as e:
    print(f"aborted: {e}", file=sys.stderr)
    sys.exit(3)
"""


def attack(tmp_path: Path, watch, who: str, families: str, timeout: float = 400,
           **overrides: object) -> tuple[dict, dict, int]:
    """Run Fig. 4 (1 s of rounds) with one rogue; its summary, the rogue's report, the exit."""
    out = tmp_path / "attack"
    ov = {"run.duration": 1.0, **overrides}
    proc = subprocess.Popen([sys.executable, "-c", ATTACK_RUN, scenario_path("fig4_ad_dat"),
                             str(out), who, families, json.dumps(ov)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        watch.scan()
    assert proc.returncode in (0, 3), err[-3000:]
    rogue = json.loads((out / "insider.json").read_text())
    assert rogue["connected"], rogue
    return summary(out), rogue, proc.returncode


def named(s: dict, reason: str) -> list[dict]:
    return [i for i in s["intrusions"] if i["reason"] == reason]


def test_forged_telemetry_status_and_a_second_token_are_named_and_change_nothing(tmp_path, watch):
    """Agent 3's identity forges its sampled telemetry (phi + 1, x moved), a status stopping it
    "by command" and accusing its neighbours, a second token under its own session, and
    floods 50,000 sealed stale estimates. The verdict is the evidence's: equal to the simulator,
    the simulator's verdict, no reason; every attack is named, by agent 3 alone; the drop
    counters in the summary are the agents' records, not the forged status's."""
    s, rogue, rc = attack(tmp_path, watch, "agent-3",
                          "forge_telemetry,forge_status,second_token,sealed_flood")
    assert rc == 0
    assert {"forge_telemetry", "forge_status", "second_token", "sealed_flood"} <= set(rogue["sent"])
    assert s["simulator"]["max_abs_diff_x"] == 0.0
    assert s["verdict"] == s["simulator"]["verdict"] == "pass" and s["verdict_reasons"] == []
    assert s["tail_max_error"] == s["simulator"]["tail_max_error"]
    forged = {i["key"].rsplit("/", 2)[-2] for i in named(s, "forged")}
    assert {"tel", "status"} <= forged, s["intrusions"]
    (tok,) = named(s, "token")
    assert "second session" in tok["detail"] and tok["sender"] == "agent-3"
    assert named(s, "flood") and {i["sender"] for i in named(s, "flood")} == {"agent-3"}
    assert {i["sender"] for i in s["intrusions"]} == {"agent-3"}, s["intrusions"]
    assert not any(i["applied"] for i in s["intrusions"])
    assert "equivocation" not in json.dumps(s["drops"])  # no accusation believed
    assert 3 not in s["evidence"]["untrusted_claims"]


def test_forged_telemetry_cannot_pass_a_run_the_evidence_fails(tmp_path, watch):
    """With the bound below the genuine tail (0.03 against ~0.04), forged telemetry moving the
    centroid could once make the verdict pass: it is the simulator's fail, and says why not."""
    s, _, rc = attack(tmp_path, watch, "agent-3", "forge_telemetry",
                      **{"expect.error_bound": 0.03, "expect.tail": [0.6, 1.0]})
    assert rc == 0
    assert s["simulator"]["verdict"] == "fail" and s["verdict"] == "fail"
    assert s["tail_max_error"] == s["simulator"]["tail_max_error"] > 0.03
    assert {i["sender"] for i in named(s, "forged")} == {"agent-3"}


def test_an_equivocation_with_a_higher_seq_is_named_and_fails_the_verdict(tmp_path, watch):
    """Another sealed x for agent 3's rounds in hand with a seq far above the genuine one's: the
    genuine copy arrives stale. The evidence (two sealed values for one round) names agent 3
    and, since its neighbours computed with the forged value, fails the verdict."""
    s, rogue, _ = attack(tmp_path, watch, "agent-3", "equivocate_seq")
    assert rogue["sent"].get("equivocate_seq", 0) > 0
    (eq,) = named(s, "equivocation")
    assert eq["sender"] == "agent-3" and eq["applied"] and eq["receivers"]
    assert any(r.startswith("agent-3 sent two different estimates") for r in s["verdict_reasons"])
    assert s["verdict"] == "fail" and s["marked"]


def test_huge_control_values_are_refused_and_the_run_is_judged(tmp_path, watch):
    """The ``inject`` identity puts d = 1e308 on agent 1's control channel: agent 1 refuses it
    (beyond run.control_limit), no state becomes non-finite, the summary is written and the
    run equals the simulator; the refusals name the identity it sealed as (the injector's)."""
    s, rogue, rc = attack(tmp_path, watch, "inject", "huge_control")
    assert rc == 0 and rogue["sent"].get("huge_control", 0) > 0
    assert s["drops"]["1"].get("bound", 0) > 0, s["drops"]
    bound = named(s, "bound")
    assert bound and bound[0]["sender"] == "injector" and "agent-1" in bound[0]["receivers"]
    assert s["simulator"]["max_abs_diff_x"] == 0.0 and s["verdict"] == "pass"


@pytest.mark.timeout(600)
def test_a_copied_token_cannot_hide_a_death(tmp_path, watch):
    """Agent 3 crashes at 0.5 s and rejoins at 1 s; the insider holds a copy of agent 3's token
    key (zenoh then shows one token: the death would be hidden, the rejoin wait for ever and the
    neighbours refuse the new incarnation). The supervisor saw the process end: the token that
    outlived it is named, declared gone to everyone, and the run goes on to its horizon, equal
    to the simulator (whose verdict, over so short a horizon after the rejoin, it shares)."""
    events = [{"t": 0.5, "kind": "crash", "agents": [3]},
              {"t": 1.0, "kind": "rejoin", "agents": [3], "state": "fresh"}]
    s, rogue, rc = attack(tmp_path, watch, "agent-3", "copy_token", timeout=600,
                          **{"run.duration": 2.0, "events": events})
    assert rc == 0 and rogue["sent"].get("copy_token", 0) > 0, rogue
    tok = named(s, "token")
    assert tok and "outlived its process" in tok[0]["detail"] and tok[0]["sender"] == "agent-3"
    assert s["rounds"] == s["rounds_completed"] == 2000
    assert s["simulator"]["max_abs_diff_x"] == 0.0 and s["verdict_reasons"] == []
    assert s["verdict"] == s["simulator"]["verdict"]
    assert {i["reason"] for i in s["intrusions"]} == {"token"}, s["intrusions"]
