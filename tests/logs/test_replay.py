"""``rhcast replay --save``: the .rrd read back with rerun's own reader (entities, rows, contents)."""

from __future__ import annotations

from collections import Counter, defaultdict

import numpy as np
import pytest
from typer.testing import CliRunner

from rhcast.records import DecisionRecord, Informed, Links, Poses, Targets, Transmission
from rhcast.tools.cli import app

pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

runner = CliRunner()


@pytest.fixture(scope="module")
def rrd(small_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("rrd") / "small.rrd"
    result = runner.invoke(app, ["replay", str(small_run.path), "--save", str(out)])
    assert result.exit_code == 0, result.output
    assert f"wrote {out}" in result.output and "rerun " in result.output
    temporal: Counter[str] = Counter()
    static: set[str] = set()
    batches = defaultdict(list)
    for chunk in RrdReader(out).stream():
        if chunk.is_static:
            static.add(chunk.entity_path)
        else:
            temporal[chunk.entity_path] += chunk.num_rows
            batches[chunk.entity_path].append(chunk.to_record_batch())
    return temporal, static, batches


def test_entities_and_row_counts(small_run, rrd):
    temporal, static, _ = rrd
    by = small_run.by_topic
    decisions = by[DecisionRecord.TOPIC]
    first = _first_informed(small_run)
    expected = {
        "/world/forest/robots": len(by[Poses.TOPIC]),
        "/world/forest/links": len(by[Links.TOPIC]),
        "/world/forest/targets": len(by[Targets.TOPIC]),
        "/plots/informed/count": 1 + int(np.sum(first > 0) - np.sum(np.isinf(first))),
        "/plots/informed/sampled": len(by[Informed.TOPIC]),
        "/plots/informed/predicted": len(decisions),
        "/plots/informed/bounds": sum(d.informed_bounds is not None for d in decisions),
        "/plots/omega": len(decisions),
        "/plots/controller/status": len(decisions),
        "/plots/controller/slack": len(decisions),
        "/plots/controller/solve_time": len(decisions),
        "/log/controller": sum(d.status != "optimal" for d in decisions),
        "/log/run": 1,
    }
    assert dict(temporal) == expected
    assert static >= {"/world/forest", "/world/forest/trees", "/world/forest/bounds", "/world/forest/trajectories",
                      "/log/run"}


def _first_informed(run) -> np.ndarray:
    first = np.full(run.config.n, np.inf)
    first[0] = 0.0  # the synthetic source
    for tr in run.by_topic[Transmission.TOPIC]:
        first[tr.receiver] = min(first[tr.receiver], tr.t)
    return first


def _column(batches, name):
    out = []
    for rb in batches:
        t = rb.column(rb.schema.names.index("sim_time")).cast("int64").to_pylist()
        v = rb.column(rb.schema.names.index(name)).to_pylist()
        out.extend(zip(t, v))
    return sorted(out, key=lambda p: p[0])


def test_robot_positions_and_colours(small_run, rrd):
    _, _, batches = rrd
    rows = _column(batches["/world/forest/robots"], "Points2D:positions")
    colours = _column(batches["/world/forest/robots"], "Points2D:colors")
    poses = small_run.by_topic[Poses.TOPIC]
    first = _first_informed(small_run)
    assert [t for t, _ in rows] == [round(p.t * 1e9) for p in poses]
    for (t, xy), (_, rgba), pose in zip(rows, colours, poses):
        np.testing.assert_allclose(np.array(xy), pose.positions, rtol=1e-6, atol=1e-5)  # float32
        orange = np.array([(c >> 24) & 0xFF == 255 and (c >> 16) & 0xFF == 140 for c in rgba])
        np.testing.assert_array_equal(orange, first <= pose.t)


def test_links_and_omega_rows(small_run, rrd):
    _, _, batches = rrd
    strips = _column(batches["/world/forest/links"], "LineStrips2D:strips")
    links = small_run.by_topic[Links.TOPIC]
    assert [len(s) for _, s in strips] == [int(np.sum(rec.in_range)) for rec in links]
    omega = _column(batches["/plots/omega"], "Scalars:scalars")
    for (_, row), d in zip(omega, small_run.by_topic[DecisionRecord.TOPIC]):
        expect = np.zeros(small_run.config.n)
        for (i, _j), w in zip(d.edges, d.omega):
            expect[i] += w
        np.testing.assert_allclose(row, expect, rtol=1e-12)
