"""Recordings Foxglove opens as they are, the live view over the Foxglove WebSocket protocol,
the export of older recordings, and the recording's rough edges (issue 13)."""

from __future__ import annotations

import asyncio
import json
import shutil
import signal
import socket
import struct
import subprocess
import time
from pathlib import Path

import jsonschema
import msgpack
import numpy as np
import psutil
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from dat_mesh.cli.bench import recorder_stream
from dat_mesh.cli.main import main
from dat_mesh.protocol import wire
from dat_mesh.results.networked import rebuild_from_segments
from dat_mesh.results.output import read_trajectory
from dat_mesh.results.recorder import Recorder, iter_messages
from dat_mesh.spec.scenario import load_scenario
from tests.conftest import READER_TIMEOUT, ROOT, SCENARIOS
from tests.netutil import cli_argv, scenario_path, summary

DERIVED = {"/derived/x", "/derived/centroid", "/derived/error", "/derived/membership",
           "/derived/events"}


def check_foxglove_ready(path: Path) -> dict[str, list[dict]]:
    """Open ``path`` with the mcap library's reader, decode every message of every channel by
    its declared message encoding and validate it against its channel's schema. Returns the
    decoded messages per topic."""
    validators: dict[int, jsonschema.Draft202012Validator] = {}
    out: dict[str, list[dict]] = {}
    with path.open("rb") as f:
        reader = make_reader(f)
        summ = reader.get_summary()
        assert summ is not None and summ.statistics.message_count > 0
        for ch in summ.channels.values():
            assert ch.message_encoding == "json", ch.topic
            assert summ.schemas[ch.schema_id].encoding == "jsonschema", ch.topic
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            v = validators.get(schema.id)
            if v is None:
                doc = json.loads(schema.data)
                jsonschema.Draft202012Validator.check_schema(doc)
                v = validators[schema.id] = jsonschema.Draft202012Validator(doc)
            obj = json.loads(message.data)
            errors = [e.message for e in v.iter_errors(obj)]
            assert not errors, f"{channel.topic} #{message.sequence}: {errors[:2]}"
            out.setdefault(channel.topic, []).append(obj)
    return out


def write_old_recording(path: Path, stream: list[tuple[str, bytes, str]]) -> None:
    """A recording as dat-mesh wrote them before issue 13: msgpack messages, JSON schemas."""
    from dat_mesh.protocol.keyexpr import parse_key

    with path.open("wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="dat-mesh", library="dat-mesh")
        schemas: dict[str, int] = {}
        chans: dict[str, int] = {}
        for i, (key, payload, kind) in enumerate(stream):
            topic = key if kind == "put" else f"{key}#delete"
            if topic not in chans:
                k = parse_key(key).kind
                if k not in schemas:
                    model = wire.MODELS.get(k)
                    data = json.dumps(model.model_json_schema()).encode() if model else b"{}"
                    schemas[k] = w.register_schema(f"dat_mesh.{k}", "jsonschema", data)
                chans[topic] = w.register_channel(topic, "msgpack", schemas[k],
                                                  {"kind": k, "sample": kind})
            w.add_message(chans[topic], 1_000_000_000 + i, payload, 1_000_000_000 + i, i)
        w.finish()


# ------------------------------------------------------------------ recordings


@pytest.mark.network
@pytest.mark.timeout(READER_TIMEOUT)
def test_recording_of_a_real_run_is_foxglove_ready(tmp_path, fig4_drill):
    """The recording of the networked Fig. 4 run (the session's attack drill, secure by
    default), copied: the test removes its trajectory to rebuild it."""
    out = tmp_path / "fig4"
    shutil.copytree(fig4_drill["drill"]["robust"]["dir"], out)
    n = fig4_drill["scenario"].n_rounds
    s = summary(out)
    msgs = check_foxglove_ready(out / "recording.mcap")
    run = f"dat/{s['run_id']}"
    assert DERIVED | {"/derived/disturbance"} <= set(msgs)
    assert {f"{run}/est/{a}" for a in range(1, 7)} <= set(msgs)
    assert {f"{run}/tel/{a}" for a in range(1, 7)} <= set(msgs)
    # one derived message per round, in order, equal to the trajectory the supervisor wrote
    err = msgs["/derived/error"]
    assert [m["k"] for m in err] == list(range(n))
    tr = read_trajectory(out / "trajectory.csv")
    for m in (err[0], err[n // 2], err[-1]):
        sel = tr["round"] == m["k"]
        assert m["max"] == pytest.approx(float(np.max(tr["err"][sel])), rel=1e-12, abs=1e-15)
        for a in range(1, 7):
            x = float(tr["x_0"][sel & (tr["agent"] == a)][0])
            assert msgs["/derived/x"][m["k"]]["x"][f"a{a}"][0] == x
    dist = msgs["/derived/disturbance"][-1]
    assert set(dist["dhat"]) == {f"a{a}" for a in range(1, 7)}
    events = [m["message"] for m in msgs["/derived/events"]]
    assert any("injection harmonic" in e for e in events), events
    assert any(e == "agent 3 is live" for e in events), events
    # the run rebuilt from its segments alone: the same rounds, the same x
    (out / "trajectory.csv").unlink()
    rebuilt = rebuild_from_segments(out)
    assert rebuilt["rounds"] == n and rebuilt["interrupted"] is False
    assert rebuilt["simulator"]["max_abs_diff_x"] == 0.0


def test_aa_dat_recording_has_the_eso_errors(tmp_path):
    """Built through the Recorder from messages encoded by the wire module (AA-DAT, Fig. 8)."""
    path = SCENARIOS / "fig8_aa_dat.toml"
    stream = recorder_stream(load_scenario(path), path.read_text(), 450)
    rec = Recorder(tmp_path / "recording.mcap")
    for key, payload, kind in stream:
        rec.record(key, payload, kind)
    rec.record("dat/bench/est/2", b"\xc1 not msgpack", "put")  # kept, base64, on its own channel
    rec.record("dat/bench/alive/agent/2", b"", "delete")
    rec.close()
    msgs = check_foxglove_ready(tmp_path / "recording.mcap")
    eso = msgs["/derived/eso"]
    assert len(eso) == 450 and "/derived/disturbance" not in msgs
    n = load_scenario(path).network.agents
    assert set(eso[0]["x_error"]) == {f"a{a}" for a in range(1, n + 1)}
    assert eso[0]["max_x_error"] == 0.0  # the stream's x-hat is x
    assert msgs["dat/bench/est/2#invalid"][0]["reason"].startswith("undecodable")
    assert msgs["dat/bench/alive/agent/2#delete"] == [{"alive": False}]
    # every received payload reads back, byte for byte, through iter_messages
    back = sorted(p for _, _, p in iter_messages(tmp_path / "recording.mcap"))
    assert back == sorted([p for _, p, _ in stream] + [b"\xc1 not msgpack", b""])


def test_export_converts_an_older_msgpack_recording(tmp_path, capsys):
    path = SCENARIOS / "fig4_ad_dat.toml"
    stream = recorder_stream(load_scenario(path), path.read_text(), 600)
    run_dir = tmp_path / "old"
    run_dir.mkdir()
    write_old_recording(run_dir / "recording.mcap", stream)
    with (run_dir / "recording.mcap").open("rb") as f:
        assert {c.message_encoding for c in make_reader(f).get_summary().channels.values()} == {"msgpack"}
    assert main(["export", str(run_dir), "--foxglove"]) == 0
    assert "recording.foxglove.mcap" in capsys.readouterr().out
    new = run_dir / "recording.foxglove.mcap"
    msgs = check_foxglove_ready(new)
    assert DERIVED | {"/derived/disturbance"} <= set(msgs)
    assert [m["k"] for m in msgs["/derived/error"]] == list(range(600))
    # the same received messages, with their original log times
    old = sorted(iter_messages(run_dir / "recording.mcap"))
    assert sorted(iter_messages(new)) == old
    assert main(["export", str(run_dir)]) == 2  # no form named: one line, exit 2
    assert "--foxglove" in capsys.readouterr().err


# ------------------------------------------------------------------ rough edges


def test_recover_refuses_a_file_that_is_not_mcap(tmp_path, capsys):
    bogus = tmp_path / "recording.mcap"
    bogus.write_text("this is not a recording\n" * 50)
    assert main(["recover", str(bogus)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not an MCAP recording" in err, err
    assert not (tmp_path / "recording.recovered.mcap").exists()


@pytest.mark.network
@pytest.mark.timeout(300)
def test_report_of_a_sigkilled_supervisor_says_what_was_recorded(tmp_path, watch):
    out = tmp_path / "sk"
    proc = subprocess.Popen(cli_argv("run", scenario_path("fig4_ad_dat"), "--out", str(out),
                                     "--quiet", "--live-timeout", "120"), cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 180  # generous: the machine may be loaded
        while time.monotonic() < deadline and proc.poll() is None:
            watch.scan()
            segs = list((out / "segments").glob("agent-*.seg"))
            if sum(p.stat().st_size for p in segs) > 400_000:
                break  # the agents' rounds are being recorded
            time.sleep(0.2)
        assert proc.poll() is None, "the run ended before it could be killed"
        kids = psutil.Process(proc.pid).children(recursive=True)
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
        psutil.wait_procs(kids, timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()
    assert not (out / "summary.json").exists()
    assert main(["report", str(out)]) == 0
    s = summary(out)
    tr = read_trajectory(out / "trajectory.csv")
    rounds = int(tr["round"].max()) + 1
    assert s["interrupted"] is True and s["verdict"] == "interrupted"
    assert 0 < s["rounds"] == rounds < 30000
    # every agent ran every round of the cut horizon: no "agents out", no spike at the cut
    assert tr["running"].all() and tr["live"].all()
    assert np.count_nonzero(tr["round"] == rounds - 1) == 6
    assert np.isfinite(tr["err"]).all()


# ------------------------------------------------------------------ live view


PROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def receive_live_errors(port: int, want: int, timeout: float) -> tuple[dict, list[dict]]:
    """A Foxglove WebSocket client: connect, find /derived/error among the advertised channels,
    subscribe, and decode ``want`` message-data frames. Returns the channel and the messages.

    It offers the protocol under both its names: ``foxglove.websocket.v1`` and
    ``foxglove.sdk.v1``, the name foxglove-sdk 0.30 servers accept (same messages, same frames)."""
    import websockets

    deadline = time.monotonic() + timeout
    while True:  # the server comes up once the run has opened its router
        try:
            ws = await websockets.connect(f"ws://127.0.0.1:{port}",
                                          subprotocols=PROTOCOLS, max_size=None)
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.2)
    async with ws:
        assert ws.subprotocol in PROTOCOLS
        channels: dict[str, dict] = {}
        got: list[dict] = []
        seen_info = False
        while time.monotonic() < deadline and len(got) < want:
            try:
                frame = await asyncio.wait_for(ws.recv(), max(0.1, deadline - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(frame, str):
                msg = json.loads(frame)
                seen_info |= msg.get("op") == "serverInfo"
                if msg.get("op") == "advertise":
                    for ch in msg["channels"]:
                        channels[ch["topic"]] = ch
                    if "/derived/error" in channels and not got:
                        cid = channels["/derived/error"]["id"]
                        await ws.send(json.dumps({"op": "subscribe",
                                                  "subscriptions": [{"id": 1, "channelId": cid}]}))
                continue
            assert frame[0] == 0x01, f"opcode {frame[0]}"
            sub, ts = struct.unpack_from("<IQ", frame, 1)
            assert sub == 1 and ts > 0
            got.append(json.loads(frame[13:]))
        assert seen_info, "no serverInfo"
        assert "/derived/error" in channels, sorted(channels)
        return channels["/derived/error"], got


@pytest.mark.network
@pytest.mark.timeout(300)
def test_live_view_streams_the_error_channel_during_a_run(tmp_path, watch):
    out = tmp_path / "live"
    port = free_port()
    proc = subprocess.Popen(cli_argv("run", scenario_path("fig4_ad_dat"), "--duration", "20",
                                     "--out", str(out), "--quiet", "--live", str(port),
                                     "--live-timeout", "120"),
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ch, got = asyncio.run(receive_live_errors(port, want=5, timeout=180))
        watch.scan()
        assert proc.poll() is None, "the run ended before the client had its messages"
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
    v = jsonschema.Draft202012Validator(json.loads(ch["schema"]))
    assert len(got) >= 5
    for m in got:
        assert not list(v.iter_errors(m)), m
        assert m["max"] >= 0 and set(m["per_agent"]) == {f"a{a}" for a in range(1, 7)}
    assert [m["k"] for m in got] == sorted(m["k"] for m in got)
    assert f"live view: ws://127.0.0.1:{port}" in err
    # the server is gone with the run
    with socket.socket() as s:
        assert s.connect_ex(("127.0.0.1", port)) != 0
    assert summary(out)["interrupted"] is True


def test_last_complete_round_follows_the_schedule():
    """A scheduled leave does not end the complete rounds; an agent whose x stops does."""
    from dat_mesh.results.networked import last_complete_round, truncate_record
    from dat_mesh.sim.simulator import Record
    from dat_mesh.spec.scenario import with_overrides

    sc = load_scenario(SCENARIOS / "fig6_leave_rejoin.toml")
    h = sc.run.dt
    sc = with_overrides(sc, **{"run.duration": 20 * h, "events": [
        {"t": 5 * h, "kind": "leave", "agents": [6]}]})
    K, n = 20, 6
    running = np.ones((K, n), bool)
    running[5:, 5] = False  # agent 6 left at round 5, as scheduled
    x = np.zeros((K, n, 1))
    x[5:, 5] = np.nan  # nobody has its x after it left
    x[13:, 1] = np.nan  # agent 2's x ends at round 12: the run was cut
    z = np.zeros((K, n, 1))
    rec = Record(np.arange(K), np.arange(K) * h, x, z, z, z, z, z, None, running, running,
                 [(0, [list(range(n))])])
    assert last_complete_round(sc, rec) == 12
    cut = truncate_record(rec, 13)
    assert cut.rounds.size == 13 and cut.running.shape == (13, n) and cut.xhat is None


def test_malformed_telemetry_costs_the_derived_channels_nothing_else(tmp_path):
    """The recorder sees messages before any check: rows the supervisor would drop are kept in
    the file, skipped by the derived channels, and the rounds around them still complete."""
    path = SCENARIOS / "fig4_ad_dat.toml"
    stream = recorder_stream(load_scenario(path), path.read_text(), 300)
    bad = [{"v": 1, "sender": 2, "seq": 9, "inc": 0,
            "rows": [{"k": 100, "t": 0.1, "x": [1.0, 2.0], "phi": [1.0], "d": [0.0]}]},
           {"v": 1, "sender": 2, "seq": 9, "inc": 0, "rows": "not rows"},
           {"v": 1, "sender": "two", "seq": 9, "rows": []}]
    rec = Recorder(tmp_path / "recording.mcap")
    for i, (key, payload, kind) in enumerate(stream):
        rec.record(key, payload, kind)
        if i == 40:
            for b in bad:
                rec.record("dat/bench/tel/2", msgpack.packb(b), "put")
    rec.close()
    assert rec.derived is not None and rec.derived.bad_rows == 1 and rec.derive_errors == 0
    with (tmp_path / "recording.mcap").open("rb") as f:
        got = {}
        for _, ch, m in make_reader(f).iter_messages(topics=["/derived/error", "dat/bench/tel/2"]):
            got.setdefault(ch.topic, []).append(json.loads(m.data))
    assert [m["k"] for m in got["/derived/error"]] == list(range(300))
    assert sum(1 for m in got["dat/bench/tel/2"] if m["seq"] == 9) == 3  # recorded as received


def _stream_rounds(stream: list[tuple[str, bytes, str]], key: str) -> list[int]:
    """Indices in ``stream`` of the telemetry messages on ``key``."""
    return [i for i, (k, _, _) in enumerate(stream) if k == key]


def test_a_token_loss_that_overtakes_the_last_telemetry_costs_no_row(tmp_path):
    """At the end of a run an agent's token loss and its last telemetry batch come on different
    delivery threads; under load the loss came first, and the last rounds were derived without
    that agent's rows (a centroid of five agents: an error of 0.55 where the run had 0.02)."""
    path = SCENARIOS / "fig4_ad_dat.toml"
    stream = recorder_stream(load_scenario(path), path.read_text(), 300)
    last = _stream_rounds(stream, "dat/bench/tel/6")[-1]
    late = stream.pop(last)
    stream.append(("dat/bench/alive/agent/6", b"", "delete"))
    stream.append(late)
    rec = Recorder(tmp_path / "recording.mcap")
    for key, payload, kind in stream:
        rec.record(key, payload, kind)
    rec.close()
    with (tmp_path / "recording.mcap").open("rb") as f:
        err = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/derived/error"])]
    assert [m["k"] for m in err] == list(range(300))
    assert all(len(m["per_agent"]) == 6 for m in err), [m["k"] for m in err if len(m["per_agent"]) < 6]
    assert rec.derived is not None and rec.derived.late_rows == 0


def test_an_agent_gone_for_the_grace_no_longer_holds_rounds_back(tmp_path):
    """A crashed agent sends no more rows: once its token has been gone for run.death_grace
    (in recording time), the rounds it would have reported are emitted without it."""
    path = SCENARIOS / "fig4_ad_dat.toml"
    sc = load_scenario(path)
    stream = recorder_stream(sc, path.read_text(), 1000)
    cut = _stream_rounds(stream, "dat/bench/tel/6")[1]  # agent 6 reported rounds 0-399
    stream = [s for i, s in enumerate(stream) if not (s[0] == "dat/bench/tel/6" and i > cut)]
    rec = Recorder(tmp_path / "recording.mcap")
    t0, grace = 1_000_000_000, int(sc.run.death_grace * 1e9)
    lost = False
    for i, (key, payload, kind) in enumerate(stream):
        now = t0 + i * 1_000 + (grace if lost else 0)
        if i == cut + 1:
            rec.record("dat/bench/alive/agent/6", b"", "delete", log_time=now)
            lost = True
            assert rec.derived is not None and rec.derived.done_k == 399  # held for the grace
            continue
        rec.record(key, payload, kind, log_time=now)
    assert rec.derived is not None and rec.derived.done_k == 999  # before the end of the file
    rec.close()


def test_live_view_decimates_a_rounds_derived_channels_as_one_frame():
    """x, centroid and error of one round (one log time) go out together or not at all,
    whichever the client subscribed to first; events and membership changes always go out;
    a raw channel is decimated on its own."""
    from dat_mesh.procs.live import LiveView

    view = LiveView(free_port())
    try:
        gap = view.min_gap_ns
        frame = ("/derived/x", "/derived/centroid", "/derived/error")
        got = {t: [] for t in frame}
        # an error channel seen first, as after a late subscription, then frames every gap / 4
        assert view.admit("/derived/error", 1_000)
        got["/derived/error"].append(1_000)
        for i in range(1, 40):
            ns = 1_000 + i * gap // 4
            for t in frame:
                if view.admit(t, ns):
                    got[t].append(ns)
        assert got["/derived/x"] == got["/derived/centroid"] == got["/derived/error"][1:]
        assert len(got["/derived/x"]) == 9  # one frame per gap of message time
        assert all(view.admit("/derived/membership", 5_000 + i) for i in range(3))
        assert all(view.admit("/derived/events", 5_000 + i) for i in range(3))
        assert view.admit("dat/r/tel/1", 10) and not view.admit("dat/r/tel/1", 11)
        assert view.admit("dat/r/tel/2", 11)  # another raw channel: its own budget
    finally:
        view.close()
