"""Figures from a small synthetic recording written through the recorder's writer."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from drho_world.cli import main  # noqa: E402
from drho_world.recording import plot  # noqa: E402
from protocol import Diag, Keys, decode, encode  # noqa: E402
from tests.helpers import assert_png_drawn  # noqa: E402
from tests.unit.test_mcap_io import _regions, synthetic_run, write_run  # noqa: E402


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    keys = Keys("plot")
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    write_run(path, keys, synthetic_run(keys, duration_s=3.0))
    return path


def test_all_kinds_write_pngs(recording, tmp_path):
    written, skipped = plot.plot_file(recording, tmp_path / "fig.png", "all")
    assert skipped == {}
    assert sorted(p.name for p in written) == sorted(f"fig-{k}.png" for k in plot.KINDS)
    for p in written:
        assert_png_drawn(p)


def test_single_kind_writes_exactly_out(recording, tmp_path):
    out = tmp_path / "paths.png"
    written, _ = plot.plot_file(recording, out, "paths")
    assert written == [out]
    assert_png_drawn(out)


def test_regions_picks_the_cycle_nearest_the_time(recording):
    data = plot.load_run(recording, regions=True, robot="b", at_s=1.01)
    assert data.robot == "b"
    assert data.regions.stamp == pytest.approx(1.0)  # regions every 0.04 s
    assert data.traj is not None and data.traj.stamp == pytest.approx(data.regions.stamp)
    assert data.names == ["a", "b"] and data.p.shape == (data.t.size, 2, 2)


def test_regions_default_prefers_cycles_with_a_map(tmp_path):
    # An early cycle with many neighbour rows but no obstacle rows (before the first scans reach
    # the regions) loses to the cycles whose regions have obstacle rows.
    keys = Keys("plot")
    items = synthetic_run(keys, duration_s=3.0)
    early = _regions(0.5, np.zeros(2), np.ones(2), k_regions=10)
    src = np.asarray(early.region_src)
    early = dataclasses.replace(
        early, cycle=999, region_src=np.where(src == 0, 2, src).astype(np.uint8)
    )
    items.append((keys.regions("a"), encode(early), items[-1][2] + 1))
    path = tmp_path / "run.mcap"
    write_run(path, keys, items)
    data = plot.load_run(path, regions=True, robot="a")
    assert data.regions.stamp != pytest.approx(0.5)
    assert np.any(np.asarray(data.regions.region_src) == 0)
    assert data.diag is data.regions  # the older name
    # Asked for that time, it is still drawn.
    assert plot.load_run(path, regions=True, robot="a", at_s=0.5).regions.cycle == 999


def test_regions_cli(recording, tmp_path):
    out = tmp_path / "reg.png"
    assert (
        main(
            [
                "plot",
                str(recording),
                "-o",
                str(out),
                "--kind",
                "regions",
                "--robot",
                "a",
                "--at",
                "2.0",
            ]
        )
        == 0
    )
    assert_png_drawn(out)


def test_unknown_robot_and_missing_data_are_clear_errors(recording, tmp_path):
    with pytest.raises(plot.PlotError, match="no robot 'zed'"):
        plot.plot_file(recording, tmp_path / "x.png", "regions", robot="zed")
    keys = Keys("nodiag")
    bare = tmp_path / "bare.mcap"
    write_run(
        bare,
        keys,
        [
            it
            for it in synthetic_run(keys, duration_s=0.5)
            if not it[0].endswith(("/diag", "/regions"))
        ],
    )
    written, skipped = plot.plot_file(bare, tmp_path / "b.png", "all")
    assert len(written) == 3 and "regions" in skipped
    with pytest.raises(plot.PlotError, match="no regions"):
        plot.plot_file(bare, tmp_path / "r.png", "regions")
    assert main(["plot", str(bare), "-o", str(tmp_path / "r.png"), "--kind", "regions"]) == 2
    not_mcap = tmp_path / "text.mcap"
    not_mcap.write_text("hello")
    assert main(["plot", str(not_mcap), "-o", str(tmp_path / "t.png")]) == 2


def test_clip_halfplanes_square_and_edge_sources():
    # |x| <= 1 (src 0), |y| <= 1 (src 1), inside a 10 m window.
    a = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]], float)
    b = np.ones(4)
    src = np.array([0, 0, 1, 1])
    poly, lab = plot.clip_halfplanes(a, b, src, (-5, 5, -5, 5))
    x, y = poly[:, 0], poly[:, 1]
    area = 0.5 * (np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    assert area == pytest.approx(4.0)
    assert sorted(lab.tolist()) == [0, 0, 1, 1]
    # Each edge (previous vertex -> vertex) lies on a row of its source.
    for i in range(len(poly)):
        mid = (poly[i - 1] + poly[i]) / 2
        on = np.isclose(a @ mid, b)
        assert set(src[on]) == {lab[i]}
    # An empty intersection.
    empty, _ = plot.clip_halfplanes(
        np.array([[1.0, 0], [-1.0, 0]]), np.array([-1.0, -1.0]), np.array([0, 0]), (-5, 5, -5, 5)
    )
    assert empty.shape == (0, 2)
    # Unbounded rows are closed by the window.
    half, lab2 = plot.clip_halfplanes(a[:1], b[:1], src[:1], (-5, 5, -5, 5))
    assert half[:, 0].max() == pytest.approx(1.0) and half[:, 0].min() == pytest.approx(-5.0)
    assert plot.SRC_WINDOW in lab2


def test_output_paths():
    assert plot.output_paths("out.png", ["paths"]) == {"paths": plot.Path("out.png")}
    many = plot.output_paths("d/out.png", ["paths", "xyt"])
    assert many["xyt"] == plot.Path("d/out-xyt.png")


def test_modes_reads_each_robots_mode_per_cycle_and_draws_them(tmp_path):
    keys = Keys("plot-modes")
    path = tmp_path / "run.mcap"
    items = []
    for key, data, t in synthetic_run(keys, duration_s=2.0):
        if key.endswith("/diag"):
            d = decode(Diag, data)
            data = encode(dataclasses.replace(d, mode="guided" if d.stamp >= 1.0 else "free"))
        items.append((key, data, t))
    write_run(path, keys, items)
    data = plot.load_run(path, modes=True)
    stamps, seq = data.modes["a"]
    assert seq[0] == "free" and seq[-1] == "guided"
    assert all((m == "guided") == (t >= 1.0) for t, m in zip(stamps, seq, strict=True))
    out = tmp_path / "modes.png"
    assert plot.plot_file(path, out, "modes", robot="a")[0] == [out]
    assert_png_drawn(out)
