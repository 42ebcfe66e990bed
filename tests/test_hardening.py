"""Nothing a path, a file, a disk or a local process does crashes a command or corrupts a
recording: each attack is the test's input, the clear outcome its assertion (exit 2 and one
line, a named failure, a recording that holds every (agent, step) exactly once)."""

from __future__ import annotations

import copy
import errno
import hashlib
import json
import os
import socket
import subprocess
import sys
import threading
import time
from array import array
from pathlib import Path

import numpy as np
import pytest

from agentd.core import telemetry_check
from agentd.core.closed_loop import AgentDynamics, AgentIntegrator, NonFiniteState
from agentd.core.laws.psillakis import Psillakis
from agentd.core.reference import simulate
from agentd.core.samples import TelemetryBatch, column_keys
from agentd.formats import rrd, wire
from agentd.formats.recording import record_trajectory
from agentd.formats.topology import load, to_toml, with_overrides
from agentd.runtime import cli
from agentd.runtime.errors import InputError
from agentd.runtime.network_checks import check_listen
from agentd.runtime.observer import Observer, ObserverOptions
from agentd.runtime.served import BatchHistory
from agentd.runtime.zenoh_config import NetworkOptions

from conftest import FIRST, agentd, assert_every_step_recorded, launch, shipped

ROOT_ONLY = pytest.mark.skipif(os.geteuid() != 0, reason="needs root (tmpfs mounts)")


def refused(argv: list[str], capsys) -> str:
    """cli.main(argv) exits 2 with exactly one line on stderr, no traceback; that line."""
    code = cli.main([str(a) for a in argv])
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err, err
    return lines[0]


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """A real recording of paper case 1 to t = 1 s."""
    path = tmp_path_factory.mktemp("rec") / "case1.rrd"
    record_trajectory(str(path), simulate(with_overrides(load(FIRST), t_end=1.0)))
    return path


# -- 3, 4: no output path overwrites an input or another output --------------------------

def command_lines(tmp: Path, recording: Path) -> tuple[dict, dict]:
    """Each command with every path option: {command: (argv without the output options,
    {output flag: path})}, and the input files (real files) by name."""
    topo = tmp / "topo.toml"
    topo.write_text(FIRST.read_text())
    rec = tmp / "in.rrd"
    rec.write_bytes(recording.read_bytes())
    zconf = tmp / "zenoh.json5"
    zconf.write_text("{}")
    return {
        "check": (["check", topo], {"--json": tmp / "o.json"}),
        "simulate": (["simulate", topo, "--t-end", "0.1"],
                     {"--record": tmp / "o.rrd", "--json": tmp / "o.json"}),
        "launch": (["launch", topo, "--t-end", "0.1", "--zenoh-config", zconf, "--insecure"],
                   {"--record": tmp / "o.rrd", "--json": tmp / "o.json"}),
        "export": (["export", rec, "--format", "csv"], {"-o": tmp / "o.csv"}),
    }, {"topology": topo, "recording": rec, "zenoh-config": zconf}


@pytest.mark.parametrize("command", ["check", "simulate", "launch", "export"])
@pytest.mark.parametrize("via", ["same path", "symlink"])
def test_no_output_path_can_be_an_input_or_another_output(command, via, tmp_path,
                                                         recording, capsys):
    """Every output option of every command, pointed at each of its inputs and at each of
    its other outputs (directly and through a symlink), is refused with exit 2, and the
    file it names is left as it was (also with --force)."""
    commands, inputs = command_lines(tmp_path, recording)
    argv, outputs = commands[command]
    used = {p for p in map(str, argv) if p in map(str, inputs.values())}
    tried = 0
    for flag in outputs:
        targets = [Path(p) for p in used] + [p for f, p in outputs.items() if f != flag]
        for target in targets:
            if not target.exists():
                target.write_text("an earlier output\n")
            before = digest(target)
            name = target if via == "same path" else tmp_path / f"link-{tried}"
            if via == "symlink":
                name.symlink_to(target)
            paths = {f: (name if f == flag else p) for f, p in outputs.items()}
            line = refused([*argv, *(x for f, p in paths.items() for x in (f, p)),
                            "--force"], capsys)
            assert "is an input" in line or "the same file as" in line, line
            assert digest(target) == before, (flag, target)
            tried += 1
    assert tried >= len(outputs)


def test_check_json_and_simulate_record_json_clashes_as_reported(tmp_path, capsys):
    """The two attacks as reported: `check FILE --json FILE` (also through a symlink) and
    `simulate --record X --json X`."""
    topo = tmp_path / "t.toml"
    topo.write_text(FIRST.read_text())
    before = digest(topo)
    assert "is an input" in refused(["check", topo, "--json", topo], capsys)
    (tmp_path / "link.toml").symlink_to(topo)
    assert "is an input" in refused(["check", topo, "--json", tmp_path / "link.toml",
                                     "--force"], capsys)
    assert digest(topo) == before
    x = tmp_path / "x"
    assert "the same file as --record" in refused(
        ["simulate", topo, "--t-end", "0.1", "--record", x, "--json", x], capsys)
    assert not x.exists()


def test_plot_never_writes_over_its_input(tmp_path, recording, capsys):
    pytest.importorskip("matplotlib")
    figs = tmp_path / "figs"
    figs.mkdir()
    disguised = figs / "overview.png"             # a recording named like a figure
    disguised.write_bytes(recording.read_bytes())
    assert "is an input" in refused(["plot", disguised, "-o", figs], capsys)
    assert disguised.read_bytes() == recording.read_bytes()


# -- 5, 6, 10: bad recordings, bad output places ------------------------------------------

def damaged(kind: str, tmp: Path, recording: Path) -> Path:
    path = tmp / f"{kind}.rrd"
    good = recording.read_bytes()
    if kind == "truncated":
        path.write_bytes(good[:len(good) // 2])
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "garbage":
        path.write_bytes(b"not a recording at all\n" * 50)
    elif kind == "all-zero":
        path.write_bytes(bytes(4096))
    elif kind.startswith("bit-flipped"):
        data = bytearray(good)
        at = int(kind.rsplit("-", 1)[1]) * len(data) // 8
        data[at] ^= 0x10
        path.write_bytes(bytes(data))
    elif kind == "directory":
        path.mkdir()
    elif kind == "fifo":
        os.mkfifo(path)
    return path


KINDS = ["truncated", "empty", "garbage", "all-zero", "directory", "fifo",
         *(f"bit-flipped-{k}" for k in range(1, 8))]


def test_random_bit_flips_are_refused_or_read_exactly(tmp_path, recording):
    """40 seeded single-bit flips anywhere in a recording: each is refused (a one-line
    RecordingError, also where Rerun's decoder would abort the process or stop early) or
    reads every number exactly as recorded (a flip in a series' colour); never a
    different value, a missing series or a missing batch."""
    import random
    from concurrent.futures import ThreadPoolExecutor
    good_bytes = recording.read_bytes()
    good = rrd.read(str(recording))
    rng = random.Random(30)
    outcomes = {"refused": 0, "exact": 0}
    paths = []
    for k in range(40):
        data = bytearray(good_bytes)
        data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
        paths.append(tmp_path / f"flip{k}.rrd")
        paths[-1].write_bytes(bytes(data))

    def read_as_plot_and_export_do(path):      # each in a child process: read_isolated
        try:
            return rrd.checked(str(path), rrd.read_isolated(str(path)))
        except rrd.RecordingError as exc:
            return exc

    with ThreadPoolExecutor(max_workers=max(2, os.cpu_count() or 2)) as pool:
        reads = list(pool.map(read_as_plot_and_export_do, paths))
    for k, (path, read) in enumerate(zip(paths, reads, strict=True)):
        if isinstance(read, rrd.RecordingError):
            assert str(path) in str(read) and "\n" not in str(read)
            outcomes["refused"] += 1
            continue
        assert read.run == good.run and read.series.keys() == good.series.keys(), k
        for entity, (steps, values) in good.series.items():
            assert np.array_equal(read.series[entity][0], steps), (k, entity)
            assert np.array_equal(read.series[entity][1], values), (k, entity)
            assert np.array_equal(read.times[entity], good.times[entity]), (k, entity)
        outcomes["exact"] += 1
    assert outcomes["refused"] > 20, outcomes


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("command", ["plot", "export"])
def test_a_bad_recording_is_one_line_and_exit_2(kind, command, tmp_path, recording, capsys):
    """A truncated, empty, garbage, bit-flipped or all-zero file, a directory or a FIFO:
    exit 2 with one line, in bounded time (a FIFO is never opened)."""
    if command == "plot":
        pytest.importorskip("matplotlib")
    path = damaged(kind, tmp_path, recording)
    argv = (["plot", path, "-o", tmp_path / "figs"] if command == "plot"
            else ["export", path, "--format", "csv", "-o", tmp_path / "out.csv"])
    outcome: dict = {}

    def run() -> None:
        outcome["code"] = cli.main([str(a) for a in argv])
    worker = threading.Thread(target=run, daemon=True)
    worker.start()
    worker.join(timeout=120)
    assert not worker.is_alive(), f"{command} of a {kind} file hangs"
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err, captured.err
    if kind.startswith("bit-flipped") and outcome["code"] == 0:
        # Only a flip in what the recording's digests do not cover (a series' colour)
        # may read: then every number reads as recorded.
        good, read = rrd.read(str(recording)), rrd.read_isolated(str(path))
        assert read.run == good.run and read.series.keys() == good.series.keys()
        for entity, (steps, values) in good.series.items():
            assert np.array_equal(read.series[entity][0], steps), entity
            assert np.array_equal(read.series[entity][1], values), entity
            assert np.array_equal(read.times[entity], good.times[entity]), entity
        return
    lines = captured.err.splitlines()
    assert outcome["code"] == 2 and len(lines) == 1 and str(path) in lines[0], captured.err


def test_output_places_that_cannot_be_written(tmp_path, recording, capsys):
    pytest.importorskip("matplotlib")
    topo = tmp_path / "t.toml"
    topo.write_text(FIRST.read_text())
    existing = tmp_path / "a-file"
    existing.write_text("x")
    assert "not a directory" in refused(["plot", recording, "-o", existing], capsys)
    assert "not a regular file" in refused(["check", topo, "--json", tmp_path], capsys)
    assert "not a regular file" in refused(["check", topo, "--json", "/dev/full",
                                            "--force"], capsys)


@ROOT_ONLY
def test_a_full_disk_at_the_end_of_a_command_is_one_line(tmp_path, capsys, tiny_disk):
    """`simulate --json` into a file system that fills up while the command runs."""
    topo = tmp_path / "t.toml"
    topo.write_text(FIRST.read_text())
    filler = tiny_disk / "filler"
    out = tiny_disk / "r.json"
    with open(filler, "wb", buffering=0) as fh:      # no room left at all
        try:
            while True:
                fh.write(b"\0" * 1024)
        except OSError:
            pass
    line = refused(["simulate", topo, "--t-end", "0.1", "--json", out], capsys)
    assert "cannot write" in line or "cannot create files" in line, line
    assert not out.exists() or out.stat().st_size == 0


# -- 7, 12, 13: numbers and sizes a file may not have -------------------------------------

def test_a_400_digit_literal_is_refused_by_every_command(write_topology, capsys):
    data = shipped(FIRST)
    data["agents"][0]["plant"]["phi"] = ["x + " + "9" * 400]
    path = write_topology(data)
    for command in ("check", "simulate", "launch"):
        line = refused([command, path], capsys)
        assert "too large for a float" in line and "999999999" not in line.split("in '")[0]


@pytest.mark.parametrize("direction", ["in", "out"])
def test_more_than_64_edges_at_one_agent_is_refused(direction, write_topology, capsys):
    """A star whose centre has 65 in- (or out-) edges; 64 passes."""
    def star(leaves: int) -> dict:
        data = copy.deepcopy(shipped(FIRST))
        template = data["agents"][0]
        data["agents"] = [{**copy.deepcopy(template), "id": "c"}] + [
            {**copy.deepcopy(template), "id": f"l{k}"} for k in range(leaves)]
        data["edges"] = [e for k in range(leaves) for e in (
            {"from": f"l{k}", "to": "c"}, {"from": "c", "to": f"l{k}"})]
        if direction == "in":      # c's out-edges spread over a chain instead
            data["edges"] = [{"from": f"l{k}", "to": "c"} for k in range(leaves)]
            data["edges"] += [{"from": "c", "to": "l0"}]
            data["edges"] += [{"from": f"l{k}", "to": f"l{k + 1}"} for k in range(leaves - 1)]
        else:
            data["edges"] = [{"from": "c", "to": f"l{k}"} for k in range(leaves)]
            data["edges"] += [{"from": f"l{leaves - 1}", "to": "c"}]
            data["edges"] += [{"from": f"l{k}", "to": f"l{k + 1}"} for k in range(leaves - 1)]
        return data
    assert cli.main(["check", str(write_topology(star(64), "ok.toml"))]) == 0
    capsys.readouterr()
    line = refused(["check", write_topology(star(65))], capsys)
    assert f"agent 'c' has more than 64 {direction}-edges" in line, line


def test_a_predicted_point_that_is_not_finite_is_refused(write_topology, capsys):
    data = shipped(FIRST)
    for agent in data["agents"]:
        agent["controller"]["xbar"] = 1.7e308
    code = cli.main(["check", str(write_topology(data))])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err and "RuntimeWarning" not in err
    assert "predicted consensus point is inf" in err, err


# -- 9: laws that the tracer cannot record, laws that overflow -----------------------------

class AbsController(Psillakis):
    """The paper's law with its neighbours' outputs moved by 0.1 |x_j|: abs() of a traced
    value, which the tracer's placeholders do not support."""

    def derivative(self, t, state, own, nbrs, weights, ops):
        moved = [[n[0] + 0.1 * abs(n[0])] for n in nbrs]
        return super().derivative(t, state, own, moved, weights, ops)


class ExplodingController(Psillakis):
    """A Nussbaum-like gain exp(zeta^2) computed with math.exp: OverflowError, where float
    arithmetic would have given inf."""

    def derivative(self, t, state, own, nbrs, weights, ops):
        import math
        d, u, signals = super().derivative(t, state, own, nbrs, weights, ops)
        return [v * math.exp(1e3 * state[-1] ** 2 + 800) for v in d], u, signals


def integrator_with(controller_class, t_steps: int = 50) -> AgentIntegrator:
    topo = load(FIRST)
    spec = topo.agents[0]
    weights = [w for _, w in topo.graph.in_neighbours(spec.id)]
    law = controller_class(spec.law.interface, **spec.law.values)
    dyn = AgentDynamics(spec.plant, law, weights)
    y0 = [*spec.state0, *law.initial_state()]
    return AgentIntegrator(dyn, y0, topo.settings.dt, traced=True)


def test_a_law_the_tracer_cannot_record_runs_as_written():
    """abs() of a traced value: the law runs as written (the subclass's own, not the base
    class's), the same floats as untraced, and no TypeError."""
    traced = integrator_with(AbsController)
    plain = AgentIntegrator(traced.dynamics, traced.y, traced.dt, traced=False)
    base = integrator_with(Psillakis)
    for _ in range(40):
        for integ in (traced, plain, base):
            integ.advance([(0, 0, 2.0), (0, 0, -1.0)])
    assert traced.y == plain.y and traced.y != base.y


def test_an_overflowing_law_is_a_non_finite_state():
    integ = integrator_with(ExplodingController)
    with pytest.raises(NonFiniteState) as info:
        for _ in range(400):
            integ.advance([(0, 0, 2.0), (0, 0, -1.0)])
    assert "state became non-finite at step" in str(info.value)


# -- 16: recorded times round-trip ---------------------------------------------------------

def test_recorded_times_are_whole_nanoseconds_of_step_dt(recording):
    rec = rrd.read(str(recording))
    steps, t = rec.steps("x/1"), rec.times["x/1"]
    assert np.array_equal(t, np.round(steps * 0.01, 9))
    assert np.array_equal(np.rint(t * 1e9).astype(np.int64), np.rint(steps * 0.01 * 1e9))


def test_step_205_reads_2_05_s(tmp_path):
    path = tmp_path / "r.rrd"
    record_trajectory(str(path), simulate(with_overrides(load(FIRST), t_end=2.1)))
    rec = rrd.read(str(path))
    assert rec.times["x/1"][205] == 2.05


# -- 11: a port whose last connection is in TIME_WAIT --------------------------------------

def test_a_port_in_time_wait_is_not_in_use_but_a_listener_is():
    server = socket.socket()
    server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    server.bind(("127.0.0.1", 0))
    server.listen()
    port = server.getsockname()[1]
    client = socket.create_connection(("127.0.0.1", port))
    accepted, _ = server.accept()
    accepted.close()                 # the server side closes first: TIME_WAIT on `port`
    time.sleep(0.1)
    client.close()
    server.close()
    with socket.socket() as plain, pytest.raises(OSError) as info:   # what it used to do
        plain.bind(("127.0.0.1", port))
    assert info.value.errno == errno.EADDRINUSE
    check_listen(f"tcp/127.0.0.1:{port}")                 # only a listener counts
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        with pytest.raises(InputError, match="port in use"):
            check_listen(f"tcp/127.0.0.1:{busy.getsockname()[1]}")


# -- 2: a TCP listener on loopback needs --keys or --insecure ------------------------------

@pytest.mark.parametrize("option", [["--listen", "tcp/127.0.0.1:7"], ["--local-links", "tcp"]])
def test_a_loopback_tcp_listener_needs_keys_or_insecure(option, capsys):
    line = refused(["launch", FIRST, *option], capsys)
    assert "lets every local user join" in line and "--insecure" in line, line


# -- 14: the JSON result on every path; checkpoints that are all corrupt -------------------

def test_launch_json_is_written_for_a_bad_topology(write_topology, tmp_path, capsys):
    data = shipped(FIRST)
    data["agents"][0]["id"] = "no spaces allowed"
    out = tmp_path / "r.json"
    assert cli.main(["launch", str(write_topology(data)), "--json", str(out)]) == 2
    lines = capsys.readouterr().err.splitlines()
    result = json.loads(out.read_text())
    assert result["status"] == "bad-input"
    assert ["error: " + r for r in result["reasons"]] == lines and lines


def test_a_json_path_that_is_itself_refused_is_not_written(tmp_path, capsys):
    topo = tmp_path / "t.toml"
    topo.write_text(FIRST.read_text())
    before = digest(topo)
    refused(["launch", topo, "--json", topo, "--force"], capsys)
    assert digest(topo) == before


def test_an_agent_whose_checkpoints_are_all_corrupt_says_so_and_exits_8(tmp_path):
    """Resumed with only corrupt checkpoints, an agent cannot rejoin (its neighbours serve
    only the last checkpoint interval): it says so at once, exit 8 (not restarted)."""
    agent_dir = tmp_path / "run" / "agent-1"
    agent_dir.mkdir(parents=True)
    for step in (500, 1000):
        (agent_dir / f"ckpt-{step:012d}.ckpt").write_bytes(b"AGENTD-CHECKPOINT-1\n" + b"x" * 99)
    result = agentd("agent", FIRST, "--id", "1", "--run-id", "corrupt", "--resume",
                    "--run-dir", tmp_path / "run", "--start-timeout", "5", timeout=60)
    assert result.returncode == 8, result.stderr
    assert "Traceback" not in result.stderr
    events = [json.loads(line) for line in result.stdout.splitlines()]
    disk = [e for e in events if e["event"] == "disk"]
    assert disk and "every one of 2 is corrupt" in disk[0]["text"] and disk[0]["fatal"]


# -- 8: the telemetry spill is bounded; a full disk is named once --------------------------

def test_the_telemetry_spill_is_a_bounded_ring_and_survives_a_restart(tmp_path):
    spill = tmp_path / "agent-1" / "telemetry.spill"
    history = BatchHistory(lambda k: f"k/{k}", capacity=2, spill=spill, spill_batches=8)
    payload = {k: bytes([k % 251]) * (900 + k % 3) for k in range(100)}
    bound = 24 + 8 * (8 + len(payload[0]) + 64)            # header, 8 slots of 8 + 964
    for k in range(100):
        history.add(k, payload[k])
        assert spill.stat().st_size <= bound                # a ring of 8 slots
    history.close()
    again = BatchHistory(lambda k: f"k/{k}", capacity=2, spill=spill, spill_batches=8)
    assert [again._get(k) for k in range(92, 100)] == [payload[k] for k in range(92, 100)]
    assert again._get(91) is None and again._get(5) is None


@pytest.fixture
def tiny_disk(tmp_path):
    mount = tmp_path / "tiny"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=96k", "tmpfs", str(mount)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {done.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True)


@ROOT_ONLY
@pytest.mark.process
@pytest.mark.parametrize("restart", ["never", "on-failure"])
def test_a_full_run_directory_is_named_once(restart, tiny_disk, tmp_path):
    """Checkpoints and the telemetry spill on a file system with no room: without restarts
    the run goes on (bit-identical, recorded) and names the full disk once; with restarts,
    which need checkpoints, the run stops at once, naming it, and nothing is restarted."""
    filler = tiny_disk / "filler"
    with open(filler, "wb", buffering=0) as fh:
        try:
            while True:
                fh.write(b"\0" * 4096)
        except OSError:
            pass
    rec = tmp_path / "r.rrd"
    result, data = launch(FIRST, tmp_path, "--t-end", "5", "--record", rec, "--run-dir",
                          tiny_disk / "run", "--checkpoint-every", "100", "--restart", restart)
    err = result.stderr
    assert "Traceback" not in err and "Errno" not in err, err
    named = [line for line in err.splitlines() if "No space left on device" in line
             and line.startswith("launcher: cannot write checkpoints")]
    assert len(named) == 1, err
    if restart == "never":
        assert result.returncode == 1, err
        assert any("No space left on device" in w for w in data["warnings"])
        topo = with_overrides(load(FIRST), t_end=5.0)
        reference = simulate(topo)
        for a in topo.agents:
            assert data["agents"][a.id]["state"] == reference.final_state[a.id]
        assert_every_step_recorded(rrd.read(str(rec)), topo)
    else:
        assert result.returncode == 3, err
        assert data["status"] == "failed" and "No space left on device" in data["reasons"][0]
        assert "restarting it" not in err


# -- 1: forged telemetry -------------------------------------------------------------------

def batch_like(topo, agent: str, k: int, x: float = 99.0, size: int | None = None,
               first: int | None = None, sender: str | None = None) -> TelemetryBatch:
    s = topo.settings
    first = k * topo.deployment.telemetry_batch if first is None else first
    count = size or min(topo.deployment.telemetry_batch, s.n_steps + 1 - first)
    cols = {c: array("d", [x] * count) for c in column_keys(topo.agent(agent).series)}
    cols["t"] = array("d", [(first + n) * s.dt for n in range(count)])
    return TelemetryBatch(sender or agent, first, count,
                          first + count == s.n_steps + 1, 0, cols)


def test_only_batches_consistent_with_the_run_are_accepted():
    topo = with_overrides(load(FIRST), t_end=10.0)
    s = topo.settings

    keys = column_keys(topo.agent("4").series)

    def why(batch: TelemetryBatch, key_agent: str = "4") -> str | None:
        return telemetry_check.inconsistency(batch, key_agent, keys, s.n_steps,
                                             topo.deployment.telemetry_batch, s.dt)
    assert why(batch_like(topo, "4", 3)) is None
    assert why(batch_like(topo, "4", 10)) is None                   # the last: 1 sample
    assert why(batch_like(topo, "1", 3), "4") == "wrong sender"
    assert why(batch_like(topo, "4", 3, size=5000)) == "wrong size"
    assert why(batch_like(topo, "4", 3, first=301)) == "not a batch boundary"
    assert why(batch_like(topo, "4", 11)) == "beyond the run"
    off = batch_like(topo, "4", 3)
    off.columns["t"][7] += 1e-9
    assert why(off) == "wrong times"
    off = batch_like(topo, "4", 3)
    off.final = True
    assert why(off) == "wrong final flag"
    assert telemetry_check.inconsistency(batch_like(topo, "4", 3), "4", (*keys, "extra"),
                                         s.n_steps, topo.deployment.telemetry_batch,
                                         s.dt) == "wrong series"
    renamed = batch_like(topo, "4", 3)
    renamed.columns["zz"] = renamed.columns.pop("zeta")
    assert why(renamed) == "wrong series"


def test_the_observer_records_one_batch_per_step_and_counts_conflicts():
    """The observer's acceptance, without a session: a forged batch of a recorded step is
    a conflict (never a second row), a refused one is counted by reason."""
    topo = with_overrides(load(FIRST), t_end=10.0)
    obs = Observer(topo, ObserverOptions(run_id="r", path="unused.rrd"), NetworkOptions())
    key = wire.telemetry_key("r", "4")
    genuine = wire.encode_telemetry(batch_like(topo, "4", 3, x=1.5))
    forged = wire.encode_telemetry(batch_like(topo, "4", 3, x=99.0))
    assert obs._accept(genuine, key) is not None
    assert obs._accept(genuine, key) is None                 # a replay: no second row
    assert obs._accept(forged, key) is None                  # a conflict: no second row
    assert obs._conflicts() == {"4": [3]}
    assert obs._accept(wire.encode_telemetry(batch_like(topo, "4", 4, size=5000)), key) is None
    assert obs._accept(genuine, wire.telemetry_key("r", "3")) is None
    assert obs.refused["wrong size"] == 1 and obs.refused["wrong sender"] == 1
    assert obs.agents["4"].batches == {3}


@pytest.mark.process
def test_forged_telemetry_makes_the_recording_suspect_never_doubled(tmp_path):
    """A second Zenoh session on the run (a TCP listener opened with --insecure) publishes
    telemetry for agents 1-4: batches of 5000 samples, batches under another agent's name,
    and well-formed batches with x = 99 at steps 500-599. The recording holds every
    (agent, step) exactly once, the forgeries of the wrong shape are counted and dropped,
    the well-formed ones are conflicts that make the run's status `suspect` (exit 3)."""
    from agentd.runtime.launcher import free_loopback_endpoint
    from agentd.runtime.zenoh_config import open_session

    from conftest import launch_alongside, wait_until_alive
    t_end = "10"
    topo = with_overrides(load(FIRST), t_end=float(t_end))
    run_id = f"forge-{os.getpid()}"
    endpoint = free_loopback_endpoint()
    stop = threading.Event()
    sent = {"n": 0}

    def forge() -> None:
        session = open_session(NetworkOptions(connect=(endpoint,)))
        pubs = {a: session.declare_publisher(wire.telemetry_key(run_id, a)) for a in "1234"}
        try:
            wait_until_alive(session, wire.observer_alive_key(run_id), stop)
            wait_until_alive(session, wire.alive_key(run_id, "4"), stop)
            deadline = time.monotonic() + 20
            while not stop.is_set() and sent["n"] < 400 and time.monotonic() < deadline:
                for a, pub in pubs.items():
                    pub.put(wire.encode_telemetry(batch_like(topo, a, 5, x=99.0 + sent["n"])))
                    pub.put(wire.encode_telemetry(batch_like(topo, a, 3, size=5000)))
                    other = "1" if a != "1" else "2"
                    pub.put(wire.encode_telemetry(batch_like(topo, other, 6)))
                    sent["n"] += 3
                time.sleep(0.01)
        finally:
            for pub in pubs.values():
                pub.undeclare()
            session.close()

    rec = tmp_path / "forged.rrd"
    result, data = launch_alongside(forge, stop, tmp_path, t_end, run_id, endpoint,
                                    "--record", str(rec))
    assert sent["n"] >= 12, sent
    assert "Traceback" not in result.stderr
    assert result.returncode == 3, result.stderr
    assert data["status"] == "suspect", data["status"]
    assert any("recording suspect: agent" in r for r in data["reasons"]), data["reasons"]
    observer = data["observer"]
    assert observer["refused"]["wrong size"] > 0 and observer["refused"]["wrong sender"] > 0
    assert set(observer["conflicts"]) == set("1234") and all(
        ks == [5] for ks in observer["conflicts"].values()), observer["conflicts"]
    recording = rrd.read(str(rec))
    assert_every_step_recorded(recording, topo)               # each step exactly once
    reference = simulate(topo)
    for a in topo.agents:
        x = recording.values(f"x/{a.id}")
        genuine = np.array(reference.samples[a.id].columns["x"])
        outside = np.r_[0:500, 600:len(genuine)]
        assert np.array_equal(x[outside], genuine[outside]), a.id
        assert np.array_equal(x[500:600], genuine[500:600]) or np.all(x[500:600] >= 99.0)
        assert data["agents"][a.id]["state"] == reference.final_state[a.id]


# -- 15: a failed run is recorded up to the failure, and the failure is marked -------------

@pytest.mark.process
def test_a_failed_run_is_recorded_and_plotted_up_to_its_failure(tmp_path, capsys):
    """Agent 3's state blows up within step 314 (its sample at t = 3.14 s is finite, a
    later RK4 stage is not): the recording holds its samples up to step 314 (not only up
    to the last whole batch, 299), marks where and why it failed (at the first step it
    has no sample of), and `agentd plot` draws it and says so."""
    data = shipped(FIRST)
    data["run"]["t_end"] = 20.0
    data["agents"][2]["plant"]["phi"] = ["x**1000"]
    data["agents"][2]["x0"] = 1.001
    path = tmp_path / "blowup.toml"
    path.write_text(to_toml(data))
    rec = tmp_path / "blowup.rrd"
    result, out = launch(path, tmp_path, "--record", rec, timeout=120)
    assert result.returncode == 3, result.stderr
    assert out["reasons"][0].startswith("agent 3: state became non-finite at step 314")
    recording = rrd.read(str(rec))
    assert np.array_equal(recording.steps("x/3"), np.arange(315))
    failures = {agent: (t, text) for agent, t, text in recording.failures}
    assert failures["3"][0] == 3.15 and "non-finite at step 314" in failures["3"][1]
    pytest.importorskip("matplotlib")
    assert cli.main(["plot", str(rec), "-o", str(tmp_path / "figs")]) == 0
    printed = capsys.readouterr().out
    assert "the run failed at t = 3.15 s: agent 3: state became non-finite" in printed
    assert (tmp_path / "figs" / "overview.png").stat().st_size > 0


# -- 2, as another user: what a loopback TCP listener lets in, and what --keys keeps out ---

TCP_PROBE = """
import json, os, sys
import zenoh                                    # loaded first, then the identity is dropped
endpoint, uid, run, ca = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
os.setgroups([]); os.setgid(uid); os.setuid(uid)
c = zenoh.Config()
for k, v in (("mode", "client"), ("scouting/multicast/enabled", False),
             ("scouting/gossip/enabled", False), ("connect/endpoints", [endpoint]),
             ("listen/endpoints", []), ("connect/timeout_ms", 2000),
             ("transport/link/tls", {"root_ca_certificate": ca,
                                     "verify_name_on_connect": False})):
    c.insert_json5(k, json.dumps(v))
out = {"uid": os.getuid()}
try:
    session = zenoh.open(c)
except Exception:
    out["zenoh"] = "refused"
else:
    keys = [str(r.ok.key_expr) for r in session.liveliness().get(f"agentd/{run}/alive/**",
                                                                 timeout=2) if r.ok]
    out["zenoh"], out["alive"] = "joined", sorted(keys)
    session.close()
print(json.dumps(out))
"""


@ROOT_ONLY
@pytest.mark.process
@pytest.mark.parametrize("mode", ["insecure", "secure"])
def test_another_local_user_and_a_loopback_listener(mode, tmp_path):
    """A user the test creates, with a Zenoh client of its own: through `--listen
    tcp/127.0.0.1:P --insecure` it joins the run and sees its agents (what the warning
    says, and why the listener is refused without --insecure); through a secure run's
    `tls/127.0.0.1:P` (`--keys`) it is refused at the handshake."""
    pytest.importorskip("cryptography")
    from test_security import _other_user

    from agentd.runtime.launcher import free_loopback_endpoint
    keys = tmp_path / "keys"
    assert cli.main(["keys", "init", str(keys)]) == 0
    assert cli.main(["keys", "issue", str(keys), "--host", "alpha",
                     "--address", "127.0.0.1"]) == 0
    endpoint = free_loopback_endpoint()
    run_id = f"other-{mode}-{os.getpid()}"
    if mode == "secure":
        endpoint = endpoint.replace("tcp/", "tls/")
        extra = ["--keys", str(keys), "--host", "alpha"]
    else:
        extra = ["--insecure"]
    proc = subprocess.Popen([sys.executable, "-m", "agentd", "launch", str(FIRST), "--t-end",
                             "20", "--run-id", run_id, "--listen", endpoint, *extra,
                             "--quiet"], cwd=tmp_path, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    uid, name = _other_user()
    seen: dict = {}
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            probe = subprocess.run([sys.executable, "-c", TCP_PROBE, endpoint, str(uid),
                                    run_id, str(keys / "ca.pem")],
                                   capture_output=True, text=True, timeout=60)
            seen = json.loads(probe.stdout)
            if mode == "secure" or len(seen.get("alive", [])) >= 4:
                break
            time.sleep(0.2)
        _, err = proc.communicate(timeout=300)
    finally:
        proc.kill()
        if name:
            subprocess.run(["userdel", name], capture_output=True)
    assert proc.returncode in (0, 1), err
    assert seen.get("uid") == uid, seen
    if mode == "insecure":
        assert "warning: --insecure" in err and "any local user can join" in err, err
        assert seen["zenoh"] == "joined", seen
        assert {f"agentd/{run_id}/alive/agent/{a}" for a in "1234"} <= set(seen["alive"])
    else:
        assert seen["zenoh"] == "refused", seen


def test_the_summary_names_a_rho_weighted_point_for_what_it_is(write_topology, capsys):
    """With rho_i that differ the predicted point is sum(omega_i xbar_i / rho_i) /
    sum(omega_i / rho_i), not omega^T xbar: `check` and the summary say which."""
    from agentd.core.summary import format_table, summarize
    data = shipped(FIRST)
    data["agents"][1]["controller"] = {"xbar": 2.0, "rho": 0.5}
    topo = load(write_topology(data))
    text = format_table(summarize(topo, {a.id: (0.0,) for a in topo.agents}))
    assert "predicted (rho-weighted)   =" in text and "omega^T xbar" not in text
    plain = load(FIRST)
    text = format_table(summarize(plain, {a.id: (0.0,) for a in plain.agents}))
    assert "predicted omega^T xbar     =" in text
    assert cli.main(["check", str(write_topology(data, "w.toml"))]) == 0
    assert "rho-weighted (predicted consensus point)" in capsys.readouterr().out


def test_a_failed_agents_last_batch_is_checked_against_the_whole_one():
    """A failed agent's partial last batch (its samples up to the failure) is recorded
    once; a whole batch for those steps later (the agent restarted) must begin with the
    same samples, and a forged partial batch is a conflict when the genuine one comes."""
    from agentd.core.telemetry_check import prefix
    topo = with_overrides(load(FIRST), t_end=10.0)
    key = wire.telemetry_key("r", "4")

    def partial(batch: TelemetryBatch, count: int, why: str) -> bytes:
        part = prefix(batch, count)
        part.failure = why
        return wire.encode_telemetry(part)
    genuine = batch_like(topo, "4", 3, x=1.5)
    for first, conflicts in ((partial(genuine, 40, "run failed: neighbour left"), {}),
                             (partial(batch_like(topo, "4", 3, x=99.0), 40, "forged"),
                              {"4": [3]})):
        obs = Observer(topo, ObserverOptions(run_id="r", path="unused.rrd"),
                       NetworkOptions())
        assert obs._accept(first, key) is not None           # recorded: 40 samples
        assert obs._accept(first, key) is None               # once
        assert obs.agents["4"].batches == set()              # not a whole batch
        assert obs._accept(wire.encode_telemetry(genuine), key) is not None
        assert obs._conflicts() == conflicts
        assert [b.failure for b in obs._marks] == [wire.decode_telemetry(first).failure]
