"""Looking at a run: the recording's layout (whole-run views, one colour per agent), compacted
files, `agentd plot` and `agentd export`."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import numpy as np
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest

from agentd.core.reference import simulate
from agentd.formats import recording, rrd
from agentd.formats.topology import load, with_overrides

from conftest import FIRST, ROOT, SECOND, agentd, in_process

matplotlib = pytest.importorskip("matplotlib")   # the .[plot] extra; .[test] installs it


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Short recorded runs of both orders (centralised: the same layout as the observer's)."""
    out = {}
    for path, t_end in ((FIRST, "20"), (SECOND, "15")):
        rec = tmp_path_factory.mktemp("rec") / f"{path.stem}.rrd"
        done = agentd("simulate", path, "--t-end", t_end, "--record", rec, timeout=120)
        assert done.returncode in (0, 1), done.stderr
        out[path.stem] = (rec, with_overrides(load(path), t_end=float(t_end)))
    return out


def test_views_show_the_whole_run_and_agents_keep_their_colour(recorded):
    bound = recording.whole_run()
    assert bound.start.kind == "infinite" and bound.end.kind == "infinite"
    assert len(set(recording.PALETTE)) == len(recording.PALETTE)
    rec_path, topo = recorded["psillakis-second-order"]
    rec = rrd.read(str(rec_path))
    for k, a in enumerate(topo.agents):
        want = int(recording.agent_colour(k)[1:] + "ff", 16)
        for entity in ("x", "v", "zeta"):
            style = rec.static[f"{entity}/{a.id}"]
            assert style["SeriesLines:colors"] == [[want]], (entity, a.id)
            assert style["SeriesLines:names"] == [[f"agent {a.id}"]]
    assert rec.run["order"] == 2 and rec.run["predicted"] == topo.predicted_consensus()
    assert rec.run["agents"] == ["1", "2", "3", "4"]


def _time_series_views(container):
    import rerun.blueprint as rrb
    for item in container.contents:
        if isinstance(item, rrb.TimeSeriesView):
            yield item
        elif hasattr(item, "contents") and not isinstance(item, rrb.View):
            yield from _time_series_views(item)


@pytest.mark.parametrize("path", [FIRST, SECOND], ids=["first-order", "second-order"])
def test_every_view_of_the_blueprint_spans_the_whole_run_in_seconds(path):
    bp = recording.blueprint(load(path))
    views = list(_time_series_views(bp.root_container))
    assert len(views) >= 7
    for view in views:
        span = view.properties["TimeAxis"].view_range.pa_array
        for side in ("start", "end"):
            union = span.field(side)
            kind = union.type[union.type_codes[0].as_py()].name
            assert kind == "Infinite", (view.name, side, kind)
        assert 0 < len(view.name) <= 20, view.name           # fits a tab title
    assert bp.time_panel.timeline == recording.TIMELINE == "sim_time"
    grid = [v.origin for v in _time_series_views(bp.root_container.contents[0])]
    second = load(path).settings.order == 2
    assert grid == ["/x", "/v" if second else "/z", "/theta_hat", "/zeta"]


def test_first_order_grid_has_no_empty_cell():
    bp = recording.blueprint(load(FIRST))
    grid = bp.root_container.contents[0]
    assert len(grid.contents) == 4


def test_finished_recordings_are_compacted(recorded):
    rec_path, _ = recorded["psillakis-first-order"]
    stats = subprocess.run([sys.executable, "-m", "rerun", "rrd", "stats", str(rec_path)],
                           capture_output=True, text=True)
    assert stats.returncode == 0, stats.stderr
    text = stats.stdout + stats.stderr
    assert "Optimization check" in text                      # the check did run
    assert "may be unoptimized" not in text, text


def png_is_a_picture(path) -> None:
    from matplotlib import image
    pixels = image.imread(path)
    assert pixels.shape[0] > 300 and pixels.shape[1] > 300
    ink = (pixels[..., :3] < 0.9).any(axis=-1).mean()
    assert 0.01 < ink < 0.9, (path, ink)                     # drawn on, not blank


@pytest.mark.parametrize("case", ["psillakis-first-order", "psillakis-second-order"])
def test_plot_writes_the_papers_figures(recorded, case, tmp_path):
    rec_path, topo = recorded[case]
    done = agentd("plot", rec_path, "-o", tmp_path, timeout=120)
    assert done.returncode == 0, done.stderr
    names = {"positions", "estimates", "nussbaum", "consensus_error", "graph", "overview",
             "nussbaum_gain", "inputs", "pi_errors"}      # a panel per declared signal
    if topo.settings.order == 2:
        names |= {"velocities", "filtered_errors"}
    assert {p.stem for p in tmp_path.glob("*.png")} == names
    for p in tmp_path.glob("*.png"):
        png_is_a_picture(p)


def test_plotted_data_are_the_recorded_data(recorded):
    from agentd.formats import figures
    rec_path, topo = recorded["psillakis-second-order"]
    rec = rrd.read(str(rec_path))
    fig = figures.overview([("run", rec)])
    panels = {ax.get_title(): ax for ax in fig.axes}
    positions = panels["positions $x_i(t)$"]
    error = panels[figures.ERROR[1]]
    reference = simulate(topo)
    for k, a in enumerate(topo.agents):
        line = positions.lines[k]
        assert line.get_label() == f"agent {a.id}"
        assert np.array_equal(line.get_ydata(), np.array(reference.samples[a.id].columns["x"]))
        assert np.array_equal(line.get_xdata(), rec.times[f"x/{a.id}"])
        assert line.get_color() == recording.agent_colour(k)
        shown = error.lines[k].get_ydata()
        want = np.abs(np.array(reference.samples[a.id].columns["x"])
                      - topo.predicted_consensus())
        assert np.array_equal(np.nan_to_num(shown), want)
    assert error.get_yscale() == "log"
    assert positions.get_xlabel() == "time $t$ [s]"
    gains = panels[figures.KNOWN["N_zeta"][1]]     # N(zeta_i) beside the hidden sign(b_i)
    assert [line.get_label() for line in gains.lines] == [
        f"agent {a.id} (sign b = {1 if a.plant.b > 0 else -1})" for a in topo.agents]
    dashed = [line for line in positions.lines if line.get_label() == "predicted"]
    assert len(dashed) == 1 and dashed[0].get_linestyle() == "--"
    assert set(dashed[0].get_ydata()) == {topo.predicted_consensus()}


def test_plot_overlays_two_runs(recorded, tmp_path):
    rec_path, _ = recorded["psillakis-first-order"]
    hold = tmp_path / "hold.rrd"
    assert agentd("simulate", FIRST, "--t-end", "20", "--coupling", "hold", "--record",
                  hold, timeout=120).returncode in (0, 1)
    from agentd.formats import figures
    runs = [("exact", rrd.read(str(rec_path))), ("hold", rrd.read(str(hold)))]
    fig = figures.overview(runs)
    positions = fig.axes[0]
    assert len([line for line in positions.lines if line.get_label().startswith("agent")]) == 8
    assert {line.get_linestyle() for line in positions.lines} == {"-", "--"}
    done = agentd("plot", rec_path, hold, "-o", tmp_path / "both", "--format", "svg",
                  timeout=120)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "both" / "positions.svg").read_text().count("<path") > 8


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_export_round_trips_every_sample_bit_for_bit(recorded, fmt, tmp_path):
    rec_path, topo = recorded["psillakis-second-order"]
    out = tmp_path / f"run.{fmt}"
    done = agentd("export", rec_path, "--format", fmt, "-o", out, timeout=120)
    assert done.returncode == 0, done.stderr
    table = pacsv.read_csv(out) if fmt == "csv" else pq.read_table(out)
    n = topo.settings.n_steps + 1
    assert table.num_rows == 4 * n
    assert table.column_names == ["agent", "step", "t", "x", "v", "z", "s", "zeta", "n_zeta",
                                  "u", "theta_hat", "dropped"]
    rec = rrd.read(str(rec_path))
    agents = np.array([str(a) for a in table.column("agent").to_pylist()])
    for a in topo.agents:
        rows = agents == a.id
        assert np.array_equal(table.column("step").to_numpy()[rows], np.arange(n))
        for column, entity in (("x", "x"), ("v", "v"), ("n_zeta", "N_zeta"), ("u", "u"),
                               ("theta_hat", "theta_hat")):
            got = table.column(column).to_numpy()[rows]
            assert np.array_equal(got, rec.values(f"{entity}/{a.id}")), (a.id, column)


def test_export_and_plot_refuse_what_is_not_a_recording(tmp_path):
    for args in (["export", tmp_path / "none.rrd", "--format", "csv", "-o", tmp_path / "x"],
                 ["plot", tmp_path / "none.rrd"]):
        done = in_process(*args)
        assert done.returncode == 2 and "no such recording" in done.stderr
        assert "Traceback" not in done.stderr


@pytest.mark.slow
@pytest.mark.skipif(not (shutil.which("chromium") and shutil.which("unshare")
                         and os.geteuid() == 0),
                    reason="needs Debian's chromium, unshare and root (tools/screenshot.py)")
def test_the_web_viewer_screenshot_shows_the_recording(recorded, tmp_path):
    """tools/screenshot.py renders a recording in Rerun's web viewer (headless Chromium in a
    loopback-only namespace): a picture of the size asked for with the agents' colours in
    it. 800 x 500, a quarter of the default: SwiftShader takes 10-17 s per 1600 x 1000 shot
    on a slow VM (59 s in all against 35 s; each colour then covers 540-580 pixels)."""
    from matplotlib import image
    rec_path, _ = recorded["psillakis-first-order"]
    out = tmp_path / "viewer.png"
    done = subprocess.run([sys.executable, str(ROOT / "tools" / "screenshot.py"), str(rec_path),
                           "-o", str(out), "--wait", "10", "--width", "800", "--height", "500"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    pixels = (image.imread(out)[..., :3] * 255).round().astype(int)
    assert pixels.shape[:2] == (500, 800)
    colours = {tuple(int(recording.agent_colour(k)[i:i + 2], 16) for i in (1, 3, 5))
               for k in range(4)}
    present = {c for c in colours
               if (np.abs(pixels - np.array(c)).sum(axis=-1) < 30).sum() > 200}
    assert present == colours, present               # every agent's line is drawn
