"""The Foxglove channels the logger derives from the records, and the run metadata, read back
with the ``mcap`` library: each derived message is the scene of ``rhcast.logs.foxglove`` built
here from the records themselves (the state the writer must carry: the last poses, the informed
set as samples and transmissions change it), on the channel it belongs to."""

from __future__ import annotations

import json

import numpy as np
import orjson
from mcap.reader import make_reader

from rhcast.logs import foxglove as fx
from rhcast.logs.codec import encode_json
from rhcast.logs.writer import METADATA_RUN, McapLogger
from rhcast.records import (DecisionRecord, Forest, Informed, Links, Poses, RunInfo, Summary, Targets,
                            Transmission)

R = 0.4  # the logger's robot radius in this test


def _json(msg) -> object:
    """A message as it reads back: the logger's JSON (non-finite as null) parsed again."""
    return orjson.loads(encode_json(msg, exact=False))


def _messages(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        msgs = [(c.topic, m.log_time, orjson.loads(m.data)) for _, c, m in reader.iter_messages(log_time_order=False)]
    return meta, msgs


def test_every_record_kind_derives_its_scene_with_the_state_it_needs(tmp_path):
    path = tmp_path / "fox.mcap"
    run = RunInfo(kind="cosim", scenario="forest-test", seed=7, config={"a": [1, 2.5]}, n=3, policy="rhc")
    forest = Forest(width=20.0, height=10.0, centers=np.array([[2.0, 3.0], [5.0, 5.0]]), radii=np.array([0.3, 0.5]))
    p1 = np.array([[1.0, 1.0], [4.0, 2.0], [8.0, 8.0]])
    p2 = p1 + 0.5
    links = Links(t=1.0, pairs=np.array([[0, 1], [1, 2]]), distance=np.array([3.2, 7.2]),
                  in_range=np.array([True, False]), los=np.array([True, False]), rate=np.array([1.0, 0.0]))
    targets = Targets(t=1.0, targets=np.array([[2.0, 2.0], [5.0, 5.0], [9.0, 9.0]]), mode=["a", "b", "c"])
    ok = DecisionRecord(t=1.0, edges=np.array([[1, 0]]), omega=np.array([0.5]), status="optimal", slack=0.0, cost=0.25,
                        iterations=3, solve_time=0.01, q=np.array([0.0, 0.6, 1.0]), target=np.array([0.0, 0.5, 0.5]))
    relaxed = DecisionRecord(t=2.0, edges=np.array([[1, 0]]), omega=np.array([2.0]), status="relaxed", slack=0.125,
                             cost=4.0, iterations=6, solve_time=0.02, q=np.array([0.0, 0.6, 1.0]),
                             target=np.array([0.0, 0.5, 0.5]), message="trust region collapsed")
    silent = DecisionRecord(t=2.5, edges=np.zeros((0, 2), dtype=np.int64), omega=np.zeros(0), status="infeasible",
                            slack=1.0, cost=0.0, iterations=0, solve_time=0.0, q=np.ones(3), target=np.ones(3))
    metrics = {f"m{k}": k for k in range(10)}
    with McapLogger(path, robot_radius=R) as log:
        log(run)
        log(forest)
        log(Poses(t=0.0, positions=p1, velocities=np.zeros((3, 2))))  # no informed set yet
        log(Informed(t=0.0, informed=np.array([1, 0, 0])))  # recolours the last poses
        log(Transmission(t=0.5, receiver=1, sender=0))
        log(Transmission(t=0.6, receiver=7, sender=0))  # not one of the robots: ignored
        log(Poses(t=1.0, positions=p2, velocities=np.zeros((3, 2))))
        log(links)
        log(targets)
        log(ok)
        log(relaxed)
        log(silent)
        log(Summary(t=3.0, metrics=metrics))
    meta, msgs = _messages(path)
    derived = [(topic, t, d) for topic, t, d in msgs if not topic.startswith("/rhcast/")]
    informed0 = np.array([True, False, False])
    informed1 = np.array([True, True, False])
    shown = ", ".join(f"m{k}={k}" for k in range(8))
    expected = [
        ("/log", 0, _json(fx.log_message(0.0, "run started: cosim 'forest-test', seed 7, 3 robots, policy rhc"))),
        ("/tf", 0, _json(fx.frame_transform(20.0, 10.0))),
        ("/scene/forest", 0, _json(fx.forest_scene(20.0, 10.0, forest.centers, forest.radii))),
        ("/scene/robots", 0, _json(fx.robots_scene(0.0, p1, None, R))),
        ("/scene/robots", 0, _json(fx.robots_scene(0.0, p1, informed0, R))),
        ("/scene/robots", 10**9, _json(fx.robots_scene(1.0, p2, informed1, R))),
        ("/scene/links", 10**9, _json(fx.links_scene(1.0, p2, links.pairs, links.in_range, links.los, links.rate, R))),
        ("/scene/targets", 10**9, _json(fx.targets_scene(1.0, targets.targets, p2, R))),
        ("/log", 2 * 10**9, _json(fx.log_message(
            2.0, "controller relaxed at t=2.000 s (slack 0.125, 6 iterations): trust region collapsed",
            level="warning", name="controller"))),
        ("/log", 2_500_000_000, _json(fx.log_message(
            2.5, "controller infeasible at t=2.500 s (slack 1, 0 iterations)", level="warning", name="controller"))),
        ("/log", 3 * 10**9, _json(fx.log_message(3.0, f"run finished at t=3.000 s: {shown}"))),
        ("/log", 3 * 10**9, _json(fx.log_message(3.0, "log closed: complete"))),
    ]
    assert [(a, b) for a, b, _ in derived] == [(a, b) for a, b, _ in expected]
    for got, want in zip(derived, expected):
        assert got[2] == want[2], got[0]
    run_meta = meta[METADATA_RUN]
    assert {k: v for k, v in run_meta.items() if k != "config"} == {
        "kind": "cosim", "scenario": "forest-test", "seed": "7", "n": "3", "policy": "rhc",
        "schema_version": str(run.schema_version)}
    assert json.loads(run_meta["config"]) == {"a": [1, 2.5]}


def test_links_and_informed_samples_before_any_poses_derive_nothing(tmp_path):
    path = tmp_path / "early.mcap"
    with McapLogger(path) as log:
        log(Informed(t=0.0, informed=np.array([True, False])))
        log(Links(t=0.0, pairs=np.array([[0, 1]]), distance=np.array([1.0]), in_range=np.array([True]),
                  los=np.array([True]), rate=np.array([1.0])))
        log(Poses(t=0.5, positions=np.zeros((3, 2)), velocities=np.zeros((3, 2))))
        log(Informed(t=0.5, informed=np.array([True, False])))  # two robots against three poses: no recolour
    _, msgs = _messages(path)
    scenes = [topic for topic, _, _ in msgs if topic.startswith("/scene/")]
    assert scenes == ["/scene/robots"]  # only the poses' own scene


def test_a_transmission_to_robot_0_recolours_it_too(tmp_path):
    # (robot 0 is not always the source: the scenarios' `source` picks it)
    path = tmp_path / "zero.mcap"
    P = np.array([[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]])
    with McapLogger(path, robot_radius=R) as log:
        log(Informed(t=0.0, informed=np.array([False, True, False])))
        log(Transmission(t=0.5, receiver=0, sender=1))
        log(Poses(t=1.0, positions=P, velocities=np.zeros((3, 2))))
    _, msgs = _messages(path)
    (scene,) = [d for topic, _, d in msgs if topic == "/scene/robots"]
    assert scene == _json(fx.robots_scene(1.0, P, np.array([True, True, False]), R))
