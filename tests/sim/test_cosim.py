"""The co-simulation loop: reproducible bit for bit, exact SI when nothing moves, the simulator's
line of sight against the closed form, records in time order, and scenario errors that name
the field."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import ks_2samp

from rhcast import records
from rhcast.comms.channel import los_probability
from rhcast.comms.stochastic import simulate_sampled
from rhcast.control.decision import Decision
from rhcast.control.mapping import coverage_anchors
from rhcast.errors import ConfigError
from rhcast.sim.cosim import CoSimulation, Recorder, run_cosim
from rhcast.sim.scenario import ScenarioConfig, load_scenario, scenario_names


class HalfCap:
    """Test policy: every candidate link at half its bound, capped at ``level`` (no solver)."""

    def __init__(self, n, dt=1.0, level=0.6):
        self.n, self.dt, self.level = n, dt, level

    def reset(self):
        pass

    def decide(self, t, x, *, topology=None):
        W = np.zeros((self.n, self.n))
        if topology is not None and topology.n_edges:
            W[topology.rows, topology.cols] = np.minimum(0.5 * topology.omega_max, self.level)
        z = np.zeros(self.n)
        edges = np.column_stack([topology.rows, topology.cols]).astype(np.int64)
        return Decision(t=t, W=W, omega=W[topology.rows, topology.cols], edges=edges, status="optimal", slack=0.0,
                        q=z, target=z, cost=0.0, iterations=0, solve_time=0.0)


def small(**changes) -> ScenarioConfig:
    """A small, fast formation scenario."""
    base = {
        "name": "test", "physics_hz": 20.0,
        "forest": {"width": 40.0, "height": 40.0, "density": 0.08, "radius": 0.3},
        "robots": {"count": 6, "radius": 0.25, "max_speed": 1.0, "max_accel": 1.0, "placement": "uniform"},
        "channel": {"range": 15.0, "beta_model": "constant", "beta": 1.0},
        "policy": {"kind": "coverage", "dt": 1.0},
        "mapping": {"kind": "formation", "sensing_radius": 6.0, "coverage_resolution": 1.0},
        "run": {"duration": 30.0, "record_hz": 5.0},
    }
    cfg = ScenarioConfig.from_dict(base)
    return cfg.updated(changes) if changes else cfg


def _tx(result_records):
    return [(r.t, r.receiver, r.sender) for r in result_records if isinstance(r, records.Transmission)]


def test_same_config_and_seed_give_the_same_transmissions_bit_for_bit():
    cfg = small(run={"stop_when_informed": False})
    runs = []
    for _ in range(2):
        rec = Recorder()
        res = CoSimulation(cfg, policy=HalfCap(6), policy_name="halfcap").run(seed=3, observers=[rec])
        runs.append((res, rec))
    (a, ra), (b, rb) = runs
    assert _tx(ra.records) == _tx(rb.records)
    assert len(_tx(ra.records)) > 0
    np.testing.assert_array_equal(a.informed_times, b.informed_times)
    pa = np.stack([r.positions for r in ra.of(records.Poses)])
    pb = np.stack([r.positions for r in rb.of(records.Poses)])
    np.testing.assert_array_equal(pa, pb)
    assert a.metrics() == b.metrics()
    # another seed changes the run
    c = CoSimulation(cfg, policy=HalfCap(6), policy_name="halfcap").run(seed=4)
    assert not np.array_equal(c.informed_times, a.informed_times)


def test_observers_get_runinfo_first_summary_last_and_records_in_time_order():
    rec = Recorder()
    res = CoSimulation(small(), policy=HalfCap(6), policy_name="halfcap").run(seed=1, observers=[rec])
    rs = rec.records
    assert isinstance(rs[0], records.RunInfo) and isinstance(rs[1], records.Forest)
    assert isinstance(rs[-1], records.Summary)
    assert sum(isinstance(r, (records.RunInfo, records.Summary, records.Forest)) for r in rs) == 3
    times = [r.t1 if isinstance(r, records.IntervalRates) else r.t for r in rs[2:]]
    assert all(b >= a for a, b in zip(times, times[1:]))
    assert rs[0].config["name"] == "test" and rs[0].n == 6 and rs[0].policy == "halfcap"
    assert rs[-1].metrics["t_inform"] == [None if v is None else v for v in res.t_inform]
    # every record survives its JSON round trip
    for r in rs[:200]:
        assert records.from_dict(type(r), r.to_dict()) == r
    # one interval record per decision, and decision times are the sample times
    dec = rec.of(records.DecisionRecord)
    iv = rec.of(records.IntervalRates)
    assert len(dec) == len(iv) and [d.t for d in dec] == [i.t0 for i in iv]
    # moment-closure bounds on E[S(t + dt)] at the decided rates: between S(t) and n
    informed = {r.t: int(r.informed.sum()) for r in rec.of(records.Informed)}
    for d in dec:
        lo, up = d.informed_bounds
        assert informed[d.t] - 1e-9 <= lo <= up <= 6 + 1e-9


def test_static_team_without_trees_matches_the_exact_sampled_simulator():
    # no trees, robots start at their anchors and stay (zero rates: targets = anchors): the
    # channel is the constant-rate SI chain W[i, j] = beta 1[d_ij <= R]
    n, box, R, beta = 6, 30.0, 13.0, 0.4
    A = coverage_anchors(n, box, box)
    # static robots: the physics rate does not matter (transmissions are exact within a step)
    cfg = small(physics_hz=10.0, forest={"width": box, "height": box, "density": 0.0},
                channel={"range": R, "beta": beta}, run={"duration": 400.0, "record_hz": 1.0})
    d = np.linalg.norm(A[:, None] - A[None], axis=-1)
    W = np.where((d <= R) & (d > 0), beta, 0.0)
    assert (W > 0).sum(axis=1).min() >= 1
    seeds = range(150)
    sim = np.array([run_cosim(cfg, seed=s).broadcast_time for s in seeds])
    x0 = np.eye(n, dtype=int)[0]
    ref = np.array([simulate_sampled(lambda t, x: W, x0, dt=1.0, t_max=400.0, rng=1000 + s).broadcast_time
                    for s in range(600)])
    assert np.all(np.isfinite(sim)) and np.all(np.isfinite(ref))
    assert ks_2samp(sim, ref).pvalue > 1e-3
    # the mean within 4 standard errors of the reference
    se = math.sqrt(sim.var(ddof=1) / sim.size + ref.var(ddof=1) / ref.size)
    assert abs(sim.mean() - ref.mean()) < 4 * se


def test_empirical_line_of_sight_matches_the_closed_form_for_robots_of_positive_radius():
    # robots placed uniformly in free space (discs clear of every tree); the first Links
    # record of each run holds the line of sight of every pair in range
    rho, rb, lam = 0.45, 0.35, 0.12
    cfg = small(forest={"width": 50.0, "height": 50.0, "density": lam, "radius": rho},
                robots={"count": 30, "radius": rb, "clearance": 0.0, "max_speed": 1.0},
                channel={"range": 25.0}, run={"duration": 1.0, "start": "placement", "record_hz": 20.0})
    bins = np.array([0.7, 3.0, 6.0, 10.0, 15.0, 25.0])
    resid = np.zeros((0, bins.size - 1))
    count = np.zeros(bins.size - 1)
    frac = np.zeros(bins.size - 1)
    for seed in range(40):
        rec = Recorder(types=(records.Links,))
        run_cosim(cfg, seed=seed, observers=[rec])
        L = rec.records[0]
        m = L.in_range
        d, los = L.distance[m], L.los[m].astype(float)
        b = np.digitize(d, bins) - 1
        ok = (b >= 0) & (b < bins.size - 1)
        p = los_probability(d[ok], density=lam, radius=rho, robot_radius=rb)
        row = np.bincount(b[ok], weights=los[ok] - p, minlength=bins.size - 1)
        resid = np.vstack([resid, row])
        count += np.bincount(b[ok], minlength=bins.size - 1)
        frac += np.bincount(b[ok], weights=los[ok], minlength=bins.size - 1)
    # cluster-robust z per bin (pairs of one forest are correlated; forests are independent)
    z = resid.sum(axis=0) / np.sqrt((resid**2).sum(axis=0))
    assert np.all(count > 150), count
    assert np.all(np.abs(z) < 4), (z, frac / count)


def test_builtin_scenarios_load_and_validate():
    assert set(scenario_names()) >= {"forest-formation", "forest-patrol", "forest-large"}
    for name in scenario_names():
        cfg = load_scenario(name)
        assert cfg.name == name
        assert ScenarioConfig.from_toml_str(cfg.to_toml()) == cfg


@pytest.mark.parametrize("changes, field", [
    ({"forest": {"density": -0.1}}, "forest.density"),
    ({"channel": {"range": 0.0}}, "channel.range"),
    ({"channel": {"range": -5.0}}, "channel.range"),
    ({"policy": {"dt": 0.03}}, "policy.dt"),
    ({"policy": {"kind": "greedy"}}, "policy.kind"),
    ({"policy": {"predictor": "exact"}, "robots": {"count": 16}}, "policy.predictor"),
    ({"mapping": {"kind": "patrol"}, "channel": {"range": 30.0}}, "mapping.kind"),
    ({"mapping": {"colour": "red"}}, "mapping.colour"),
    ({"run": {"duration": "long"}}, "run.duration"),
    ({"robots": {"placement": "points", "points": [[5.0, 5.0]] * 6}}, "run.start"),
])
def test_bad_scenario_fields_are_config_errors_naming_the_field(changes, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        small(policy={"kind": "rhc"}).updated(changes)


def test_more_robots_than_the_box_holds_is_a_config_error():
    cfg = small(forest={"width": 10.0, "height": 10.0, "density": 0.5},
                robots={"count": 60, "radius": 0.5, "max_speed": 1.0})
    with pytest.raises(ConfigError, match="robots.count"):
        run_cosim(cfg, seed=0)


def test_unknown_scenario_lists_the_valid_ones():
    with pytest.raises(ConfigError, match="forest-formation"):
        load_scenario("forest-nope")


def test_patrol_spreads_the_message_only_by_visits():
    cfg = small(physics_hz=10.0, forest={"width": 40.0, "height": 40.0, "density": 0.02},
                robots={"count": 4, "max_speed": 1.0},
                channel={"range": 8.0, "beta": 0.5},
                policy={"kind": "open-loop", "mu": 0.3, "dt": 2.0},
                mapping={"kind": "patrol", "tau_c": 2.0, "contact_distance": 1.2, "visit_range": 30.0},
                run={"duration": 600.0, "record_hz": 1.0})
    rec = Recorder(types=(records.Targets, records.Transmission))
    res = run_cosim(cfg, seed=2, observers=[rec])
    assert res.complete
    visits = {m for t in rec.of(records.Targets) for m in t.mode if m.startswith("visit:")}
    assert visits
    # coverage only: everyone stays home, out of range, and nobody is ever informed
    idle = run_cosim(cfg.updated({"policy": {"kind": "coverage"}, "run": {"duration": 100.0}}), seed=2)
    assert idle.t_inform[1] is None and idle.n_transmissions == 0


def test_anchors_in_a_thicket_move_to_the_nearest_free_point():
    from rhcast.sim.cosim import _free_points
    from rhcast.sim.forest import Forest

    # a tree on the anchor inside a ring of eight touching trees: radial pushes land in the ring
    ang = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    ring = np.column_stack([10 + 1.1 * np.cos(ang), 10 + 1.1 * np.sin(ang)])
    forest = Forest(width=20.0, height=20.0, centers=np.vstack([[10.0, 10.0], ring]), radii=np.full(9, 0.6))
    P = _free_points(forest, np.array([[10.0, 10.0], [3.0, 3.0]]), 0.25, 0.1)
    gap = forest.clearance(P, 0.25)
    assert np.all(gap >= 0.1)
    np.testing.assert_array_equal(P[1], [3.0, 3.0])  # a free anchor stays where it is
    # the nearest free ring point: no candidate on a smaller ring (0.25 m apart) is free, and
    # the ring's outer edge (1.1 + 0.6 + 0.25 + 0.1 = 2.05 m) bounds the distance
    d = np.linalg.norm(P[0] - [10.0, 10.0])
    assert d <= 2.05 + 0.25 + 1e-9
    circle = np.column_stack([np.cos(np.linspace(0, 2 * np.pi, 24, endpoint=False)),
                              np.sin(np.linspace(0, 2 * np.pi, 24, endpoint=False))])
    for rad in np.arange(0.25, d - 0.125, 0.25):
        assert np.all(forest.clearance(10.0 + rad * circle, 0.25) < 0.1)


def _ctrl_c_in_compiled_code():
    """What a Ctrl-C inside compiled code that calls back into Python raises."""
    try:
        raise KeyboardInterrupt
    except KeyboardInterrupt as exc:
        raise SystemError("<built-in function x> returned a result with an exception set") from exc


class CtrlCAtThirdDecision(HalfCap):
    """HalfCap, interrupted at its third decision as a wrapped Ctrl-C."""

    def __init__(self, n):
        super().__init__(n)
        self.calls = 0

    def decide(self, t, x, *, topology=None):
        self.calls += 1
        if self.calls == 3:
            _ctrl_c_in_compiled_code()
        return super().decide(t, x, topology=topology)


def test_a_ctrl_c_surfacing_as_another_error_is_an_interrupt_with_its_summary():
    rec = Recorder()
    with pytest.raises(KeyboardInterrupt):
        CoSimulation(small(), policy=CtrlCAtThirdDecision(6), policy_name="x").run(seed=1, observers=[rec])
    summary = rec.records[-1]
    assert isinstance(summary, records.Summary) and summary.metrics["interrupted"] is True
    assert summary.t == pytest.approx(2.0)  # the samples at 0 and 1 s ran; the one at 2 s was interrupted
    # without observers it is a plain KeyboardInterrupt too
    with pytest.raises(KeyboardInterrupt):
        CoSimulation(small(), policy=CtrlCAtThirdDecision(6), policy_name="x").run(seed=1)


def test_other_errors_of_a_policy_are_not_interrupts():
    class Broken(HalfCap):
        def decide(self, t, x, *, topology=None):
            raise SystemError("a real failure")

    with pytest.raises(SystemError, match="a real failure"):
        CoSimulation(small(), policy=Broken(6), policy_name="x").run(seed=1, observers=[Recorder()])
