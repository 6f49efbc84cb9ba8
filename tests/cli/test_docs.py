"""The README and the pages of docs/ say what the command line does: every command they show is
accepted by the real parser of the program it names, every scenario they name resolves, the
cheap ones run as printed, the quick start is two commands, and the links lead somewhere."""

from __future__ import annotations

import argparse
import re
import shlex
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from dat_mesh.cli.main import build_parser, main
from dat_mesh.spec.catalog import resolve
from tests.conftest import ROOT

PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
PROGRAMS = ("dat-mesh", "dat-mesh-agent", "dat-mesh-injector", "zenohd")
#: scenario arguments that stand for one (NAME, FILE, SCEN...), not a scenario's name
PLACEHOLDER = re.compile(r"^[A-Z_]+$")


def code_blocks(text: str) -> Iterator[tuple[str, str]]:
    """(language, body) of every fenced block."""
    for m in re.finditer(r"^```(\w*)\n(.*?)^```", text, re.S | re.M):
        yield m.group(1), m.group(2)


def commands(page: Path) -> list[list[str]]:
    """The command lines of a page's shell blocks: one per line (``\\`` continues it), a
    leading ``$ `` and trailing comments dropped, only lines running one of PROGRAMS."""
    out = []
    for lang, body in code_blocks(page.read_text()):
        if lang not in ("", "sh", "bash", "console"):
            continue
        joined = re.sub(r"\\\n\s*", " ", body)
        for line in joined.splitlines():
            line = line.strip().removeprefix("$ ")
            if not re.match(rf"^({'|'.join(PROGRAMS)})(\s|$)", line) or re.match(
                    r"^[\w-]+ [\w-]+: ", line):
                continue  # not a command, or a program's output ("dat-mesh run: error: ...")
            words = shlex.split(line, comments=True)
            if words and words[0] in PROGRAMS:
                out.append(words)
    return out


def all_commands() -> list[tuple[str, list[str]]]:
    return [(f"{p.relative_to(ROOT)}: {shlex.join(w)}", w) for p in PAGES for w in commands(p)]


def parsers() -> dict[str, Callable[[], argparse.ArgumentParser]]:
    import agents.__main__
    import injector.__main__

    return {"dat-mesh": build_parser, "dat-mesh-agent": agents.__main__.build_parser,
            "dat-mesh-injector": injector.__main__.build_parser}


COMMANDS = all_commands()


def test_the_pages_show_commands():
    shown = {p.name for p in PAGES for _ in commands(p)}
    assert {"README.md", "running.md", "scenarios.md", "drills.md", "security.md",
            "deployment.md", "foxglove.md", "benchmarks.md"} <= shown


@pytest.mark.parametrize("where, words", COMMANDS, ids=[c[0] for c in COMMANDS])
def test_every_command_shown_exists_in_the_cli(where, words):
    prog, *args = words
    if prog == "zenohd":  # the official router: its configuration file, as creds writes it
        assert args[0] == "-c" and args[1].endswith("/router/zenohd.json5"), where
        return
    try:
        a = parsers()[prog]().parse_args(args)
    except SystemExit as e:
        pytest.fail(f"{where}: rejected by {prog}'s parser (exit {e.code})")
    scenario = getattr(a, "scenario", None)
    if scenario and not PLACEHOLDER.match(scenario):
        assert resolve(scenario), where  # raises, naming it, when it names nothing


#: the commands cheap enough to run as printed (in-process, seconds each)
CHEAP = [(w, c) for w, c in COMMANDS if c[0] == "dat-mesh" and (
    c[1] in ("scenarios", "gains", "creds") or c[1] == "simulate"
    or c[1:3] == ["drill", "attack"] and "--sim" in c)]


@pytest.mark.parametrize("where, words", CHEAP, ids=[c[0] for c in CHEAP])
def test_the_cheap_commands_run_as_printed(where, words, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # their --out runs/... land here
    quiet = ["--quiet"] if words[1] in ("simulate", "drill") else []
    rc = main([*words[1:], *quiet])
    err = capsys.readouterr().err
    assert rc == 0, f"{where}: exit {rc}\n{err}"
    assert "warning" not in err or "drill" in words, f"{where}: {err}"


def inline_api_calls() -> list[tuple[str, str]]:
    """The API calls the pages show inline (`` `Scenario.load(...)` ``), with their page."""
    return [(p.name, m.group(1)) for p in PAGES
            for m in re.finditer(r"`((?:dat_mesh\.)?Scenario\.load\([^`]*\))`", p.read_text())]


def test_the_inline_api_calls_run_as_printed():
    import dat_mesh

    calls = inline_api_calls()
    assert calls, "the pages show no inline Scenario.load call"
    for where, call in calls:
        sc = eval(call, {"dat_mesh": dat_mesh, "Scenario": dat_mesh.Scenario})  # noqa: S307
        assert isinstance(sc, dat_mesh.Scenario), (where, call)


def test_the_quick_start_is_two_commands():
    text = (ROOT / "README.md").read_text()
    quick = text.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    (_, body), *_ = code_blocks(quick)
    assert [line.split("#")[0].strip() for line in body.strip().splitlines()] == [
        "make demo", "make test"]


def test_the_documented_live_timeout_is_the_clis():
    parser = build_parser()
    run = next(a for a in parser._actions if a.dest == "command").choices["run"]
    default = next(a.default for a in run._actions if a.dest == "live_timeout")
    said = set()
    for page in PAGES:
        said |= {float(x) for x in re.findall(r"`--live-timeout`, default (\d+) s",
                                              " ".join(page.read_text().split()))}
    assert said == {default}, said


def test_links_lead_to_files():
    for page in PAGES:
        for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", page.read_text()):
            if target.startswith("http"):
                continue
            assert (page.parent / target).exists(), f"{page.name}: {target}"


@pytest.mark.network
@pytest.mark.timeout(400)
def test_the_readme_tour_runs_as_printed(tmp_path, watch):
    """The tour's commands in order, in an empty directory (the attack drills and the live
    view, long or waiting for a client, are the drills' and the live view's own tests)."""
    import subprocess
    import sys

    tour = [w for w in commands(ROOT / "README.md") if "intrude" not in w and "--live" not in w]
    assert [w[1] for w in tour] == ["scenarios", "simulate", "run", "compare", "report", "gains",
                                    "drill"]
    for words in tour:
        r = subprocess.run([sys.executable, "-m", "dat_mesh.cli.main", *words[1:]], cwd=tmp_path,
                           capture_output=True, text=True, timeout=300)
        watch.scan()
        assert r.returncode == 0, f"{shlex.join(words)}: exit {r.returncode}\n{r.stderr[-2000:]}"
        if words[1] == "compare":  # the networked run equals the simulator, over the same rounds
            assert "max |x_a - x_b| = 0 over 18000 rows" in r.stdout and "warning" not in r.stderr
    assert (tmp_path / "runs" / "fig4" / "report" / "index.html").is_file()
