"""Hostile inputs: files, options and output paths. Each gets one line per problem and exit 2
before anything starts, in bounded time and memory; never a traceback."""

from __future__ import annotations

import asyncio
import copy
import json
import os
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agentd.formats.topology import to_toml
from agentd.runtime import cli
from agentd.runtime.launcher import MAX_LINE, lines

from conftest import FIRST, SECOND, agentd, in_process, shipped

BASE = shipped(FIRST)


def check(path, *extra, capsys) -> tuple[int, str]:
    code = cli.main(["check", str(path), *extra])
    return code, capsys.readouterr().err


def doc(**changes) -> dict:
    data = copy.deepcopy(BASE)
    for dotted, value in changes.items():
        target = data
        keys = dotted.split(".")
        for key in keys[:-1]:
            target = target[int(key)] if key.isdigit() else target[key]
        target[keys[-1]] = value
    return data


def assert_refused(code: int, err: str, *needles: str) -> None:
    assert code == 2, err
    assert "Traceback" not in err
    lines_ = [ln for ln in err.splitlines() if ln]
    assert lines_ and all(ln.startswith("error: ") for ln in lines_), err
    for needle in needles:
        assert needle in err, (needle, err)


RAW_FILES = {
    "binary": (b"\x00\xff\xfe" * 100, ["not UTF-8"]),
    "invalid utf-8": (b'name = "\xc3\x28"\n', ["not UTF-8"]),
    "nested 5000 deep": (b"a = " + b"[" * 5000 + b"]" * 5000 + b"\n", ["nested too deeply"]),
    "400-digit integer": (to_toml(doc()).encode().replace(b"x0 = 1.0", b"x0 = " + b"9" * 400, 1),
                          ["x0", "too large"]),
    "huge file": (b"#" * (2 << 20), ["larger than"]),
}


@pytest.mark.parametrize("name", list(RAW_FILES))
def test_raw_hostile_files(name, tmp_path, capsys):
    content, needles = RAW_FILES[name]
    path = tmp_path / "bad.toml"
    path.write_bytes(content)
    assert_refused(*check(path, capsys=capsys), str(path), *needles)


@pytest.mark.parametrize(("changes", "needles"), [
    ({"run.dt": 5e-324}, ["run.dt", ">= 1e-09"]),
    ({"run.dt": 1e-10, "run.t_end": 1e300}, ["run.t_end", "<= 1e+09"]),
    ({"run.t_end": 1e15, "run.dt": 0.01}, ["run.t_end"]),
    ({"run.t_end": 1e6, "run.dt": 0.01}, ["run.t_end", "limit of 10000000", "--max-steps"]),
    ({"edges.0.weight": 1e308}, ["edges[0]", "weight", "<= 1e+06"]),
    ({"agents.0.plant.phi": ["x"] * 1000, "agents.0.plant.theta": [1.0] * 1000},
     ["plant.phi", "1000 terms"]),
    ({"agents.0.plant.phi": ["9**9**9**9"]}, ["plant.phi[0]", "initial state"]),
    ({"agents.0.plant.phi": ["x/0"]}, ["plant.phi[0]", "initial state"]),
    ({"agents.1.plant.phi": ["log(-1)"]}, ["agents[1]", "plant.phi[0]", "initial state"]),
    ({"agents.0.plant.phi": ["1e999"]}, ["plant.phi[0]", "initial state"]),
    ({"name": "evil\x1b[2J\x1b[31m"}, ["name", "printable"]),
])
def test_hostile_values(changes, needles, write_topology, capsys):
    t0 = time.monotonic()
    assert_refused(*check(write_topology(doc(**changes)), capsys=capsys), *needles)
    assert time.monotonic() - t0 < 5


def test_the_step_limit_can_be_raised(write_topology, capsys):
    path = write_topology(doc(**{"run.t_end": 1e6}))
    assert cli.main(["check", str(path), "--max-steps", "100000000"]) == 0


def test_too_many_agents_is_refused_quickly(tmp_path, capsys):
    agents = "".join(f'[[agents]]\nid = "{k}"\nx0 = 1.0\nplant = {{b = 1.0, theta = [1.0], '
                     f'phi = ["x"]}}\n' for k in range(5000))
    path = tmp_path / "many.toml"
    path.write_text('[run]\norder = 1\ndt = 0.01\nt_end = 1.0\n[defaults]\nrho = 0.1\n'
                    'nu = 0.1\ngamma = 0.1\n' + agents + '[[edges]]\nfrom = "0"\nto = "1"\n')
    t0 = time.monotonic()
    assert_refused(*check(path, capsys=capsys), "5000 agents", "--max-agents")
    assert time.monotonic() - t0 < 5


@pytest.mark.parametrize("kind", ["directory", "fifo", "dev-zero", "missing"])
def test_special_files_are_refused_without_reading(kind, tmp_path, capsys):
    path = {"directory": tmp_path, "fifo": tmp_path / "fifo", "dev-zero": "/dev/zero",
            "missing": tmp_path / "nope.toml"}[kind]
    if kind == "fifo":
        os.mkfifo(path)
    t0 = time.monotonic()
    code, err = check(path, capsys=capsys)
    assert_refused(code, err, "not a regular file" if kind != "missing" else "not found")
    assert time.monotonic() - t0 < 2


def test_check_summarises_a_large_graph(capsys, tmp_path):
    from agentd.core.generate import ring_with_chords
    path = tmp_path / "ring.toml"
    path.write_text(to_toml(ring_with_chords(300)))
    assert cli.main(["check", str(path)]) == 0
    out = capsys.readouterr().out
    assert len(out) < 2000 and "300 x 300" in out


@pytest.mark.parametrize(("args", "needle"), [
    (["--start-timeout", "0"], "--start-timeout"),
    (["--start-timeout", "nan"], "--start-timeout"),
    (["--start-timeout", "-3"], "--start-timeout"),
    (["--agents", "1,1", "--run-id", "x"], "'1' given more than once"),
])
def test_bad_launch_options(args, needle):
    result = in_process("launch", FIRST, *args)
    assert result.returncode == 2, result.stderr
    assert needle in result.stderr and "Traceback" not in result.stderr


@pytest.mark.parametrize(("value", "needle"), [
    ("garbage((", "AbstractRuntimeParam"),               # not RON for Zenoh's runtimes
    ("(rx: (worker_threads: 0))", "cannot be set to 0"),  # panics in Zenoh's own threads
])
def test_a_bad_zenoh_runtime_is_refused_before_anything_starts(value, needle, tmp_path):
    """ZENOH_RUNTIME replaces agentd's (placement.HANDOVER_RUNTIME) in every child: one
    Zenoh cannot start with is one line, exit 2, before any agent; the JSON result says
    so (it is written on every path)."""
    result = agentd("launch", FIRST, "--json", tmp_path / "r.json", timeout=60,
                    env={"ZENOH_RUNTIME": value})
    assert result.returncode == 2, result.stderr
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: ZENOH_RUNTIME={value!r}: "), lines
    assert needle in lines[0]
    data = json.loads((tmp_path / "r.json").read_text())
    assert data["status"] == "bad-input" and data["reasons"] == [lines[0][len("error: "):]]


def test_output_paths_are_checked_before_anything_starts(tmp_path):
    existing = tmp_path / "old.rrd"
    existing.write_bytes(b"keep me")
    topo = tmp_path / "topo.toml"
    topo.write_bytes(FIRST.read_bytes())
    cases = [
        (["--record", str(topo)], "is an input"),
        (["--record", str(existing)], "exists (use --force"),
        (["--record", "/dev/full"], "not a regular file"),
        (["--record", str(tmp_path)], "not a regular file"),
        (["--json", str(tmp_path / "no" / "such" / "dir.json")], "does not exist"),
        (["--record", "/proc/agentd.rrd"], "cannot create files in /proc"),  # even as root
    ]
    for args, needle in cases:
        result = in_process("launch", topo, "--t-end", "0.1", *args)
        assert result.returncode == 2, (args, result.stderr)
        assert needle in result.stderr and "Traceback" not in result.stderr, result.stderr
    assert existing.read_bytes() == b"keep me" and topo.read_bytes() == FIRST.read_bytes()


def test_simulate_into_a_closed_pipe_is_quiet(tmp_path):
    import subprocess
    import sys
    proc = subprocess.run(f"{sys.executable} -m agentd simulate {FIRST} --t-end 1 | head -c 10",
                          shell=True, capture_output=True, text=True, timeout=60)
    assert "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr


def test_simulate_stops_cleanly_when_the_state_becomes_non_finite(write_topology, tmp_path):
    path = write_topology(doc(**{"agents.2.plant.phi": ["x**1000"], "agents.2.x0": 1.01,
                                 "run.t_end": 20.0}))
    out = tmp_path / "r.json"
    result = agentd("simulate", path, "--json", out, timeout=60)
    assert result.returncode == 4, result.stderr
    assert "Traceback" not in result.stderr
    assert "agent 3: state became non-finite at step" in result.stderr
    import json
    assert json.loads(out.read_text())["status"] == "failed"


def test_a_child_line_of_any_length_is_read():
    async def read(data: bytes) -> list[bytes]:
        stream = asyncio.StreamReader()
        stream.feed_data(data)
        stream.feed_eof()
        return [line async for line in lines(stream)]

    huge = b"x" * (3 * MAX_LINE)
    got = asyncio.run(read(b"a\n" + huge + b"\nb\n" + huge))
    assert got == [b"a", huge[:MAX_LINE], b"b", huge[:MAX_LINE]]
    assert asyncio.run(read(b"one\ntwo")) == [b"one", b"two"]


# --- a structure-aware fuzz of the parser: mutations of the shipped files ---------------------
LEAVES = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(10 ** 30), max_value=10 ** 30),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=30),
    st.lists(st.floats(allow_nan=True), max_size=4), st.just([]), st.just({}),
    st.sampled_from(["x", "sin(x)", "__import__('os')", "x**9**9", "v", "1/x", "lambda: 0"]),
)


def paths_of(data, prefix=()):
    if isinstance(data, dict):
        for k, v in data.items():
            yield (*prefix, k)
            yield from paths_of(v, (*prefix, k))
    elif isinstance(data, list):
        for k, v in enumerate(data):
            yield (*prefix, k)
            yield from paths_of(v, (*prefix, k))


@st.composite
def mutated(draw):
    data = copy.deepcopy(draw(st.sampled_from([BASE, shipped(SECOND)])))
    for _ in range(draw(st.integers(1, 4))):
        paths = list(paths_of(data))
        path = draw(st.sampled_from(paths))
        parent = data
        for key in path[:-1]:
            parent = parent[key]
        action = draw(st.sampled_from(["replace", "delete", "duplicate"]))
        if action == "delete":
            del parent[path[-1]]
        elif action == "duplicate" and isinstance(parent, list):
            parent.append(copy.deepcopy(parent[path[-1]]))
        else:
            parent[path[-1]] = draw(LEAVES)
    return data


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                   HealthCheck.function_scoped_fixture])
@given(data=mutated())
def test_fuzzed_topologies_give_exit_0_or_2_never_a_traceback(data, tmp_path, capsys):
    path = tmp_path / "fuzz.toml"
    try:
        path.write_text(to_toml(data))
    except (TypeError, ValueError):
        return                                   # not expressible as TOML (e.g. None)
    code = cli.main(["check", str(path)])
    err = capsys.readouterr().err
    assert code in (0, 2), err
    if code == 2:
        assert err and all(ln.startswith("error: ") for ln in err.splitlines() if ln), err


class _Flood:
    """A subscriber's channel that never runs dry (a peer flooding the telemetry key)."""

    class _Sample:
        key_expr = "agentd/r/agent/1/telemetry"

        class payload:                                      # as on a Zenoh sample
            @staticmethod
            def to_bytes() -> bytes:
                return b"\x93not a batch"

    def __init__(self, count: float = float("inf")) -> None:
        self.left = count

    def try_recv(self):
        if self.left <= 0:
            return None
        self.left -= 1
        return self._Sample()


def test_a_telemetry_flood_cannot_keep_the_observer_from_its_sign_of_life():
    """The observer records for at most DRAIN_BUDGET_S per tick, so its progress beat (the
    launcher kills a child silent for 5 s) comes round even when batches arrive faster than
    they are recorded; the last drain at the end takes everything."""
    from agentd.formats.topology import load
    from agentd.runtime import observer
    from agentd.runtime.zenoh_config import NetworkOptions
    obs = observer.Observer(load(FIRST), observer.ObserverOptions(run_id="r", path="x.rrd"),
                            NetworkOptions())
    obs.telemetry = _Flood()
    t0 = time.monotonic()
    obs._drain()
    assert time.monotonic() - t0 < observer.DRAIN_BUDGET_S + 0.5
    assert obs.bad_messages > 0                              # counted, never recorded
    obs.telemetry, obs.bad_messages = _Flood(50_000), 0
    obs._drain(budget_s=float("inf"))
    assert obs.bad_messages == 50_000
