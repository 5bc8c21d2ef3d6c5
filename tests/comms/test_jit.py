"""The compiled RK4 of the moment closure computes the numpy map bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from rhcast.comms import _jit
from rhcast.comms import moment_closure as mc
from rhcast.comms.closure_sensitivity import q_upper_jacobian
from tests.conftest import on_numpy_path, random_rates, run_in_fresh_process


@pytest.fixture(autouse=True)
def _kernels_on(kernels_on):
    """Every test here starts with the kernels on (``kernels_on`` in tests/conftest.py)."""


@pytest.fixture
def numpy_path():
    _jit.use_jit(False)
    yield
    _jit.use_jit(True)


def _numpy_rk4(W, x0, hh, steps):
    """The reference: ``steps`` calls of ``rk4_step`` on ``Closure.rhs``, written out here."""
    cl = mc.Closure(W)
    y = mc.Closure.initial(np.asarray(x0, dtype=np.float64))
    for _ in range(steps):
        y = mc.rk4_step(lambda v: cl.rhs(0.0, v), y, hh)
    return y


def test_numba_is_available():
    # numba is a dependency: the fast path must be the one users get
    assert _jit.jit_available()


@pytest.mark.parametrize("n, p, unit", [(2, 1.0, False), (9, 0.4, False), (30, 0.15, False), (12, 0.3, True)])
def test_compiled_rk4_equals_the_numpy_steps(n, p, unit):
    rng = np.random.default_rng(n)
    W = random_rates(rng, n, p)
    if unit:
        W = (W > 0).astype(float)
    x0 = np.zeros(n)
    x0[rng.choice(n, size=max(1, n // 4), replace=False)] = 1
    cl = mc.Closure(W)
    for hh, steps in ((0.05, 1), (0.1, 13), (0.7, 4)):
        ref = _numpy_rk4(W, x0, hh, steps)
        got = _jit.closure_rk4(mc.Closure.initial(x0), n, cl.rows, cl.cols, cl._w, hh, steps)
        np.testing.assert_array_equal(got, ref)


def test_compiled_rk4_leaves_its_input_alone():
    rng = np.random.default_rng(3)
    W = random_rates(rng, 6, 0.5)
    cl = mc.Closure(W)
    y0 = mc.Closure.initial(np.eye(6)[0])
    before = y0.copy()
    _jit.closure_rk4(y0, 6, cl.rows, cl.cols, cl.w, 0.1, 5)
    np.testing.assert_array_equal(y0, before)


def test_off_returns_none_and_the_callers_fall_back(numpy_path):
    cl = mc.Closure(np.array([[0.0, 0.0], [1.0, 0.0]]))
    assert _jit.closure_rk4(mc.Closure.initial(np.array([1.0, 0.0])), 2, cl.rows, cl.cols, cl.w, 0.1, 3) is None


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_q_alone_equals_the_q_of_the_jacobian_pass(seed):
    # q alone goes through the compiled RK4; with decision edges the numpy pass that records
    # the stages for the tangent computes it: both must agree exactly
    rng = np.random.default_rng(seed)
    n = 20
    W = random_rates(rng, n, 0.2)
    x0 = np.zeros(n, dtype=int)
    x0[rng.choice(n, 3, replace=False)] = 1
    rows, cols = np.nonzero(W)
    none = np.zeros(0, dtype=np.int64)
    q_alone, J0 = q_upper_jacobian(W, x0, 0.8, none, none)
    q_full, _ = q_upper_jacobian(W, x0, 0.8, rows, cols)
    q_rows, _ = q_upper_jacobian(W, x0, 0.8, rows, cols, nodes=[])
    assert J0.shape == (n, 0)
    np.testing.assert_array_equal(q_alone, q_full)
    np.testing.assert_array_equal(q_rows, q_full)
    assert np.all(q_alone[x0 == 1] == 0.0) and np.all((q_alone >= 0) & (q_alone <= 1))


def test_rk4_method_is_the_same_with_and_without_the_kernel():
    rng = np.random.default_rng(7)
    W = random_rates(rng, 15, 0.3)
    x0 = np.eye(15)[2]
    t = np.array([0.0, 0.13, 0.5, 0.5, 1.7])
    fast = mc.solve(W, x0, t, method="rk4")
    _jit.use_jit(False)
    try:
        slow = mc.solve(W, x0, t, method="rk4")
    finally:
        _jit.use_jit(True)
    for field in ("ui", "li", "un", "ln", "lower", "upper"):
        np.testing.assert_array_equal(getattr(fast, field), getattr(slow, field))
    assert fast.nfev == slow.nfev


def _random_jacobian_cases(seed, trials, n_hi, rate_zero_links):
    """Random ``(W, x0, dt, rows, cols, nodes)``: 2 to ``n_hi - 1`` nodes, a few informed,
    every third case with a subset of rows; with ``rate_zero_links`` also decision edges at
    rate 0 (ties in every term downstream of an unreached node)."""
    rng = np.random.default_rng(seed)
    for trial in range(trials):
        n = int(rng.integers(2, n_hi))
        W = random_rates(rng, n, rng.uniform(0.1, 0.5) if rate_zero_links else rng.uniform(0.2, 0.6))
        if rate_zero_links:
            A = rng.random((n, n)) < 0.3
            np.fill_diagonal(A, False)
            rows, cols = np.nonzero(A | (W > 0))
        else:
            rows, cols = np.nonzero(W > 0)
        x0 = np.zeros(n, dtype=int)
        x0[rng.choice(n, int(rng.integers(1, max(2, n // 3))), replace=False)] = 1
        dt = float(rng.uniform(0.1, 2.0))
        nodes = None if trial % 3 else rng.choice(n, size=max(1, n // 2), replace=False)
        yield W, x0, dt, rows, cols, nodes


def _assert_kernels_match_numpy(fn, cases):
    """``fn(W, x0, dt, rows, cols, nodes=...)`` gives the same ``(q, J)`` with and without the kernels."""
    for W, x0, dt, rows, cols, nodes in cases:
        q1, J1 = fn(W, x0, dt, rows, cols, nodes=nodes)
        _jit.use_jit(False)
        try:
            q0, J0 = fn(W, x0, dt, rows, cols, nodes=nodes)
        finally:
            _jit.use_jit(True)
        np.testing.assert_array_equal(q1, q0)
        np.testing.assert_array_equal(J1, J0)


def test_tangent_pass_equals_the_numpy_pass_bit_for_bit():
    # random closures with decision edges at rate 0, nodes subsets and horizons: q and J
    # exactly those of the numpy pass
    _assert_kernels_match_numpy(q_upper_jacobian, _random_jacobian_cases(11, 25, 26, rate_zero_links=True))


def test_q_from_an_edge_list_equals_q_from_the_matrix():
    from rhcast.comms.closure_sensitivity import q_upper_on_edges

    rng = np.random.default_rng(5)
    for trial in range(30):
        n = int(rng.integers(1, 30))
        W = random_rates(rng, n, rng.uniform(0.05, 0.6), scale=float(rng.uniform(0.1, 30.0)))
        A = (rng.random((n, n)) < 0.2) | (W > 0)  # some listed edges at rate 0
        np.fill_diagonal(A, False)
        rows, cols = np.nonzero(A)
        x = rng.random(n) < 0.3
        x[rng.integers(n)] = True
        dt = [0.0, 0.05, 1.0, 3.0][trial % 4]
        none = np.zeros(0, dtype=np.int64)
        expected = q_upper_jacobian(W, x.astype(int), dt, none, none)[0]
        got = q_upper_on_edges(n, rows, cols, W[rows, cols], x, dt)
        np.testing.assert_array_equal(got, expected)


def test_link_layer_states_equal_the_numpy_updates():
    # robots wandering in a forest: every update's pairs, distances, range and line-of-sight
    # flags and rates, and the cache counters, exactly those of the numpy path
    from rhcast.comms.channel import LinkLayer

    rng = np.random.default_rng(2)
    trees = rng.uniform(0.0, 40.0, (300, 2))
    layers = {flag: LinkLayer(trees, 0.4, R=12.0, beta=1.0, planning_range=15.0, margin=0.5)
              for flag in (True, False)}
    P = rng.uniform(0.0, 40.0, (10, 2))
    V = rng.normal(0.0, 0.1, (10, 2))
    for step in range(300):
        if step % 40 == 0:
            V = rng.normal(0.0, 0.1, (10, 2))
        P = np.clip(P + V, 0.0, 40.0)
        states = {}
        for flag, layer in layers.items():
            _jit.use_jit(flag)
            try:
                states[flag] = layer.update(P.copy())
            finally:
                _jit.use_jit(True)
        for name in ("pairs", "distance", "in_range", "los", "rate"):
            np.testing.assert_array_equal(getattr(states[True], name), getattr(states[False], name))
    assert layers[True].stats == layers[False].stats
    assert layers[True].stats.refreshes > 0 and layers[True].stats.rebuilds > 1


def test_without_numba_the_numpy_path_runs(monkeypatch):
    # a machine where numba cannot be imported or compile: the kernels report unavailable,
    # and every caller computes the same numbers with numpy
    rng = np.random.default_rng(9)
    W = random_rates(rng, 12, 0.3)
    x0 = np.eye(12, dtype=int)[0]
    rows, cols = np.nonzero(W)
    q_ref, J_ref = q_upper_jacobian(W, x0, 0.7, rows, cols)

    def broken():
        raise ImportError("no numba here")

    monkeypatch.setattr(_jit, "_compile", broken)
    monkeypatch.setitem(_jit._STATE, "kernels", None)
    monkeypatch.setitem(_jit._STATE, "failed", False)
    assert not _jit.jit_available()
    assert _jit.kernel("packed_tangent") is None and not _jit.warm_up()
    q, J = q_upper_jacobian(W, x0, 0.7, rows, cols)
    np.testing.assert_array_equal(q, q_ref)
    np.testing.assert_array_equal(J, J_ref)


@pytest.mark.parametrize("method", ["RK45-kinks", "DOP853", "RK45"])
def test_adaptive_integrators_are_the_same_with_and_without_the_kernel(method):
    # the compiled right-hand side (and branch codes, and the incremental update of
    # RK45-kinks) changes nothing: the same steps, evaluations and bounds bit for bit
    rng = np.random.default_rng(13)
    W = random_rates(rng, 40, 0.08)
    x0 = np.zeros(40)
    x0[[0, 5]] = 1
    t = np.linspace(0.0, 2.0, 7)
    fast = mc.solve(W, x0, t, method=method)
    _jit.use_jit(False)
    try:
        slow = mc.solve(W, x0, t, method=method)
    finally:
        _jit.use_jit(True)
    for field in ("ui", "li", "un", "ln"):
        np.testing.assert_array_equal(getattr(fast, field), getattr(slow, field))
    assert (fast.nfev, fast.nlocal) == (slow.nfev, slow.nlocal)


def test_unit_rate_closure_codes_equal_the_numpy_codes():
    rng = np.random.default_rng(17)
    W = (random_rates(rng, 30, 0.15) > 0).astype(float)
    cl = mc.Closure(W)
    y = rng.uniform(-0.1, 1.1, 4 * 30)
    f1, c1 = cl.rhs_codes(y)
    _jit.use_jit(False)
    try:
        f0, c0 = cl.rhs_codes(y)
        r0 = cl.rhs(0.0, y)
    finally:
        _jit.use_jit(True)
    np.testing.assert_array_equal(f1, f0)
    np.testing.assert_array_equal(c1, c0)
    np.testing.assert_array_equal(cl.rhs(0.0, y), r0)


@pytest.mark.parametrize("n", [4, 15, 60])
def test_formation_targets_equal_the_numpy_newton(n):
    # the separation-target solver (dense Newton below 41 robots, sparse above): the same
    # iterates bit for bit with the compiled objective, gradient and Hessian
    from rhcast.control.mapping import formation_targets

    rng = np.random.default_rng(n)
    A = rng.uniform(0.0, 50.0, (n, 2))
    pairs = np.array([(a, b) for a in range(n) for b in range(a + 1, n) if rng.random() < 0.2] or [(0, 1)])
    d_star = rng.uniform(0.5, 10.0, len(pairs))
    start = A + rng.normal(0.0, 1.0, A.shape)
    fast = formation_targets(A, pairs, d_star, w_anchor=1.0, w_link=100.0, start=start)
    _jit.use_jit(False)
    try:
        slow = formation_targets(A, pairs, d_star, w_anchor=1.0, w_link=100.0, start=start)
    finally:
        _jit.use_jit(True)
    np.testing.assert_array_equal(fast, slow)
    assert not np.array_equal(fast, A)  # the links pulled


def test_numpys_pairwise_sum_is_reproduced():
    from rhcast.comms import _jit_kernels as K

    rng = np.random.default_rng(0)
    for size in [0, 1, 7, 8, 9, 30, 127, 128, 129, 200, 1000, 4099]:
        x = rng.normal(size=size) * 10.0 ** rng.uniform(-3, 3, size=size)
        assert K._pairwise_sum(x, 0, size) == np.sum(x)
    P = rng.normal(size=(100, 2))
    assert K._pairwise_sum(P.reshape(-1), 0, 200) == np.sum(P)


def test_the_environment_switch_selects_the_numpy_path():
    import subprocess
    import sys

    code = "from rhcast.comms import _jit; print(_jit.jit_active(), _jit.kernel('rk4') is None)"
    for value, expected in (("1", "False True"), ("", "True False")):
        env = dict(__import__("os").environ, RHCAST_NO_JIT=value)
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
        assert out.stdout.strip() == expected


def test_transmissions_equal_the_numpy_draws():
    # random informed sets and link rates: the same transmissions (times, receivers,
    # senders) and the same generator state afterwards, with and without the kernels
    from rhcast.comms.channel import transmit

    rng = np.random.default_rng(21)
    n = 12
    pairs = np.array([(a, b) for a in range(n) for b in range(a + 1, n)])
    informed = 0
    for trial in range(60):
        x = rng.random(n) < rng.uniform(0.1, 0.9)
        rate = np.where(rng.random(len(pairs)) < 0.4, rng.uniform(0.0, 3.0, len(pairs)), 0.0)
        h = float(rng.choice([0.02, 0.5, 5.0]))
        out = {}
        for flag in (True, False):
            _jit.use_jit(flag)
            try:
                g = np.random.default_rng(trial)
                out[flag] = (transmit(x, pairs, rate, h, rng=g), g.random())
            finally:
                _jit.use_jit(True)
        (a, ga), (b, gb) = out[True], out[False]
        np.testing.assert_array_equal(a.time, b.time)
        np.testing.assert_array_equal(a.receiver, b.receiver)
        np.testing.assert_array_equal(a.sender, b.sender)
        assert ga == gb
        informed += a.receiver.size
    assert informed > 20  # most steps informed someone: the comparison is not vacuous


def test_robot_motion_in_a_forest_equals_the_numpy_steps():
    # two copies of one world, one stepped with the kernels and one without: the same
    # positions, velocities, contacts and transmissions at every physics step
    from rhcast.sim.cosim import world_config
    from rhcast.sim.scenario import load_scenario
    from rhcast.sim.world import World

    cfg = load_scenario("forest-formation")
    wcfg, _ = world_config(cfg, 3)
    worlds = {flag: World(wcfg) for flag in (True, False)}
    for w in worlds.values():
        w.reset(seed=3)
    rng = np.random.default_rng(3)
    contacts = 0
    for k in range(400):
        if k % 80 == 0:  # new targets, some of them inside the forest's thickets
            T = np.clip(worlds[True].positions + rng.normal(0.0, 10.0, (wcfg.robots.count, 2)), 1.0, 59.0)
            for w in worlds.values():
                w.set_targets(T)
        infos = {}
        for flag, w in worlds.items():
            _jit.use_jit(flag)
            try:
                infos[flag] = w.step()
            finally:
                _jit.use_jit(True)
        np.testing.assert_array_equal(worlds[True].positions, worlds[False].positions)
        np.testing.assert_array_equal(worlds[True].velocities, worlds[False].velocities)
        a, b = infos[True], infos[False]
        np.testing.assert_array_equal(a.contacts, b.contacts)
        assert [(t.t, t.receiver, t.sender) for t in a.transmissions] == \
               [(t.t, t.receiver, t.sender) for t in b.transmissions]
        contacts += int(np.asarray(a.contacts).sum())
    assert contacts > 0  # robots touched trees: the contact code ran


@pytest.mark.parametrize("kind", ["receiver", "sender", "link"])
def test_qp_assembly_equals_the_numpy_assembly(kind):
    # random SCP subproblems on every budget kind, capped and not, with rows of every class
    # (always positive, never positive, in between): the same CSC matrices, vectors and
    # cones, and the same Clarabel solutions
    from rhcast.control import _qp
    from rhcast.control.budget import Budget

    rng = np.random.default_rng({"receiver": 1, "sender": 2, "link": 3}[kind])
    for trial in range(25):
        n = int(rng.integers(3, 14))
        A = rng.random((n, n)) < 0.4
        np.fill_diagonal(A, False)
        A[1, 0] = True
        if kind == "link":  # symmetric links
            A = A | A.T
        bud = Budget.build(A.astype(float), mu=float(rng.uniform(0.5, 3.0)), kind=kind,
                           omega_min=float(rng.choice([0.0, 0.01])))
        if trial % 2:
            caps = np.where(rng.random(bud.n_edges) < 0.3, 0.0, rng.uniform(0.1, 2.0, bud.n_edges))
            bud = bud.capped(caps)
        E = bud.n_edges
        center = bud.even_split()
        k = int(rng.integers(1, n + 1))
        jac = np.where(rng.random((k, E)) < 0.5, -rng.uniform(0.0, 1.0, (k, E)), 0.0)
        off = rng.uniform(-0.5, 1.5, k)
        radius = float(rng.uniform(0.05, 2.0))
        act = np.flatnonzero(bud.active)
        lb = np.full(E, bud.omega_min) if bud.lower is None else bud.lower
        ub = np.full(E, bud.omega_max) if bud.upper is None else bud.upper
        fast = _qp._assemble_compiled(bud, act, lb, ub, center, radius, jac, off, 1e3)
        slow = _qp._assemble(bud, act, lb, ub, center, radius, jac, off, 1e3)
        for a, b in ((fast[0], slow[0]), (fast[2], slow[2])):
            assert a.shape == b.shape
            np.testing.assert_array_equal(a.indptr, b.indptr)
            np.testing.assert_array_equal(a.indices, b.indices)
            np.testing.assert_array_equal(a.data, b.data)
        np.testing.assert_array_equal(fast[1], slow[1])
        np.testing.assert_array_equal(fast[3], slow[3])
        np.testing.assert_array_equal(fast[6], slow[6])
        assert fast[5] == slow[5] and [str(c) for c in fast[4]] == [str(c) for c in slow[4]]
        w1, s1 = _qp.solve_qp(bud, center, radius, jac, off, 1e3)
        _jit.use_jit(False)
        try:
            w0, s0 = _qp.solve_qp(bud, center, radius, jac, off, 1e3)
        finally:
            _jit.use_jit(True)
        assert s1 == s0
        if w0 is not None:
            np.testing.assert_array_equal(w1, w0)


def test_priming_the_kernels_changes_no_result():
    # the co-simulation primes the kernels by a tiny run before its own: a run is the same
    # whether or not the priming happened in this process
    from rhcast.sim import cosim
    from rhcast.sim.scenario import load_scenario

    cfg = load_scenario("forest-formation", overrides={"run": {"duration": 4.0}})
    first = cosim.run_cosim(cfg, seed=2)
    assert cosim._PRIMED["done"]
    cosim._PRIMED["done"] = False  # prime again inside the next run
    again = cosim.run_cosim(cfg, seed=2)
    assert first.t_inform == again.t_inform and first.coverage == again.coverage
    np.testing.assert_array_equal(first.informed_times, again.informed_times)
    np.testing.assert_array_equal(first.coverage_trace, again.coverage_trace)


def test_exact_jacobian_contraction_equals_the_numpy_sums():
    # blocks of contraction terms, kernel against the numpy twin, with zero weights (which the
    # kernel skips) and a subset of target bits; and both against the definition
    from rhcast.comms import sensitivity

    rng = np.random.default_rng(5)
    for m, k in ((1, 1), (4, 3), (7, 7), (9, 2)):
        N = 1 << m
        tbits = np.sort(rng.choice(m, size=max(1, m - 1), replace=False)).astype(np.int64)
        U = rng.random((6, N)) * (rng.random((6, N)) < 0.6)
        blocks = [(np.array([5, 3, 4], dtype=np.int64), rng.random((3, N, k))),
                  (np.array([0], dtype=np.int64), rng.random((1, N, k)))]
        out = {}
        for on in (True, False):
            G, H0 = np.zeros((tbits.size, N // 2, k)), np.zeros((N, k))
            _jit.use_jit(on)
            try:
                for rows, Z in blocks:
                    sensitivity._accumulate(U, rows, Z, tbits, G, H0)
            finally:
                _jit.use_jit(True)
            out[on] = (G, H0)
        np.testing.assert_array_equal(out[True][0], out[False][0])
        np.testing.assert_array_equal(out[True][1], out[False][1])
        G_ref, H0_ref = np.zeros_like(out[True][0]), np.zeros_like(out[True][1])
        for rows, Z in blocks:
            for a, z in zip(rows, Z):
                H0_ref += U[a][:, None] * z
                for j, t in enumerate(tbits):
                    clear = [s for s in range(N) if not (s >> t) & 1]  # increasing: their rank
                    for c, s in enumerate(clear):
                        G_ref[j, c] += U[a, s] * z[s + (1 << t)]
        np.testing.assert_allclose(out[True][0], G_ref, rtol=1e-14)
        np.testing.assert_allclose(out[True][1], H0_ref, rtol=1e-14)


def test_exact_jacobian_equals_the_numpy_path_bit_for_bit():
    from rhcast.comms.sensitivity import uninformed_jacobian

    _assert_kernels_match_numpy(uninformed_jacobian, _random_jacobian_cases(12, 12, 11, rate_zero_links=False))


#: Every kernel name its callers ask :func:`rhcast.comms._jit.kernel` for (written out here,
#: from the call sites in comms/, control/ and sim/).
KERNEL_NAMES = ("stage_record", "packed_dep", "moved_beyond", "min_disc_gap",
                "arrival_velocity", "closure_rhs_codes", "formation_parts", "formation_system",
                "transmit_edges", "settle_begin", "project_first", "qp_assemble", "qp_dual", "rk4_tangent_step",
                "jac_accumulate", "qp_link", "pair_max", "feedback_gains", "coverage_count", "table_separations",
                "pair_index", "observe_sums", "motion_control", "motion_push", "motion_settle", "project_discs",
                "link_update", "gather_refresh", "rebuild_pairs", "fp_delays", "fp_search", "frontier_size",
                "frontier_fires", "ledger_add", "points_equal", "rmc_jacobian", "rmc_q_edges", "rmc_live",
                "settle_step", "link_step",
                # the mapping's glue (tests/control/test_jit_mapping_glue.py, tests/sim/test_targets_glue.py)
                "pairs_within", "topology_arrays", "observe_feedback", "team_targets",
                # the controller's per-decision glue (tests/control/test_jit_controller_glue.py)
                "link_caps", "repair_link_capped", "unreached", "broyden_pattern", "rmc_q_violation",
                "water_levels", "state_i8")
#: Kernels that need numpy's own BLAS symbols (``_jit_kernels.NUMPY_BLAS``; ``None`` without them).
BLAS_KERNEL_NAMES = ("formation_newton", "formation_bounds", "separation_solve", "model_merit")


def test_every_registered_kernel_is_named_here():
    # a kernel added to the loader without a name here would escape the fresh-process check
    assert set(_jit._kernels()) == set(KERNEL_NAMES) | set(BLAS_KERNEL_NAMES) | {"rk4"}


def test_a_fresh_process_loads_every_kernel_by_name():
    # the loader's state is per process, so it is judged in new ones
    code = (
        "import numpy as np\n"
        "from rhcast.comms import _jit\n"
        f"names = {KERNEL_NAMES!r}\n"
        "print(_jit.jit_active(), _jit.jit_available(), all(callable(_jit.kernel(n)) for n in names))\n"
        "from rhcast.comms import moment_closure as mc\n"
        "y0 = mc.Closure.initial(np.array([1.0, 0.0]))\n"
        "y = _jit.closure_rk4(y0, 2, np.array([1]), np.array([0]), None, 0.1, 3)\n"
        "print(y is not None and y.shape == y0.shape and bool(np.all(np.isfinite(y))) and y[1] > 0)\n"
        "print(_jit.warm_up(), _jit.warm_up(), _jit.kernel('rk4') is not None)\n"
    )
    assert run_in_fresh_process(code) == ["True", "True", "True", "True", "True", "True", "True"]
    code_off = ("from rhcast.comms import _jit\n"
                f"names = {KERNEL_NAMES!r}\n"
                "print(_jit.jit_active(), _jit.jit_available(), any(_jit.kernel(n) is not None for n in names), "
                "_jit.warm_up())\n")
    assert run_in_fresh_process(code_off, no_jit="1") == ["False", "True", "False", "False"]


def test_the_loader_in_this_process_from_a_fresh_state():
    # _kernels, _compile and warm_up run here from a cleared state (and the state is put back)
    saved = dict(_jit._STATE)
    try:
        _jit._STATE.update(kernels=None, failed=False, warm=False, enabled=True)
        assert _jit.jit_available() and _jit.jit_active()
        loaded = _jit._STATE["kernels"]
        assert set(KERNEL_NAMES) | {"rk4"} <= set(loaded)
        assert all(callable(_jit.kernel(n)) for n in KERNEL_NAMES)
        assert _jit._kernels() is loaded  # loaded once
        assert _jit.warm_up() and _jit._STATE["warm"] and _jit.warm_up()
        _jit.use_jit(False)
        assert not _jit.jit_active() and _jit.jit_available()
        assert _jit.kernel("rk4_tangent_step") is None and not _jit.warm_up()
        assert _jit.closure_rk4(np.zeros(8), 2, np.array([1]), np.array([0]), None, 0.1, 1) is None
        _jit.use_jit(True)
        # a load that fails leaves the numpy path for the process, and says so
        _jit._STATE.update(kernels=None, failed=True)
        assert not _jit.jit_available() and not _jit.jit_active() and _jit.kernel("rk4") is None
        assert not _jit.warm_up()
        # a Ctrl-C during the load is an interrupt, not a failure
        _jit._STATE.update(kernels=None, failed=False)
        real = _jit._compile

        def interrupted():
            try:
                raise KeyboardInterrupt
            except KeyboardInterrupt as exc:
                raise SystemError("returned a result with an exception set") from exc

        _jit._compile = interrupted
        try:
            with pytest.raises(KeyboardInterrupt):
                _jit.jit_available()
            assert not _jit._STATE["failed"]
            _jit._compile = lambda: (_ for _ in ()).throw(ImportError("no numba"))
            assert not _jit.jit_available() and _jit._STATE["failed"]
        finally:
            _jit._compile = real
    finally:
        _jit._STATE.clear()
        _jit._STATE.update(saved)


def test_compiled_rk4_takes_any_integer_and_float_arrays():
    # the wrapper converts its arguments to the kernel's one layout (int64 edges, float64
    # rates and state): int32 edges, integer rates and a list state give the same steps
    y0 = mc.Closure.initial(np.array([1.0, 0.0, 0.0]))
    rows, cols = np.array([1, 2]), np.array([0, 1])
    ref = _jit.closure_rk4(y0, 3, rows, cols, np.array([2.0, 1.0]), 0.05, 4)
    got = _jit.closure_rk4(list(y0), 3, rows.astype(np.int32), cols.astype(np.int32), np.array([2, 1]), 0.05, 4)
    np.testing.assert_array_equal(got, ref)
    np.testing.assert_array_equal(_jit.closure_rk4(y0, 3, rows, cols, None, 0.05, 4),
                                  _jit.closure_rk4(y0, 3, rows, cols, np.ones(2), 0.05, 4))


# ---------------------------------------------------------------- the dual QP solver's kernel

#: Shapes of the random dual-QP instances; each instance has one of them for sure and the
#: others (except ``k0``) at random.
DUAL_SHAPES = ("k0", "fixed_rows", "singletons", "flat", "edge_totals", "big_rho", "ties", "few_iter",
               "big_groups")


def _dual_case(rng, shape):
    """A random ``solve_groups`` instance ``(args, max_iter)`` with the shape ``shape``.

    Rows are linearised-constraint-like (mostly negative entries, offsets that put the zero
    of most rows inside their range over the box). ``ties`` makes breakpoints coincide at
    every multiplier: variables of one group with the same column and box (both events
    tie), with the same column and a box that starts where the other's ends (a leave ties
    with an enter), and variables without entries (``u = -0``) on quarter-grid boxes.
    ``big_groups`` has groups of 20-80 variables (more events than the insertion sort
    finishes, so the merge sort runs).
    """
    on = {f: f == shape or (f != "k0" and rng.random() < 0.25) for f in DUAL_SHAPES}
    ng = int(rng.integers(1, 4 if on["big_groups"] else 7))
    if on["singletons"]:
        sizes = np.ones(ng, dtype=np.int64)
    else:
        sizes = rng.integers(20, 81, ng) if on["big_groups"] else rng.integers(1, 7, ng)
    grp = rng.permutation(np.repeat(np.arange(ng), sizes))
    V = grp.size
    k = 0 if on["k0"] else int(rng.integers(1, 10))
    Jv = np.where(rng.random((k, V)) < rng.uniform(0.1, 1.0), rng.uniform(-1.0, 0.25, (k, V)), 0.0)
    if k:
        Jv[np.arange(k), rng.integers(0, V, k)] = -rng.uniform(0.1, 1.0, k)  # every row has an entry
    lo = rng.uniform(0.0, 0.5, V)
    hi = lo + rng.uniform(0.0, 1.5, V)
    if on["flat"]:  # lo == hi, and one whole group without room (no events)
        flat = (rng.random(V) < 0.4) | (grp == rng.integers(ng))
        hi[flat] = lo[flat]
    if on["ties"]:
        lo = np.round(lo * 4) / 4
        hi = lo + np.round((hi - lo) * 4) / 4
        for _ in range(int(rng.integers(1, 4))):
            members = np.flatnonzero(grp == rng.integers(ng))
            if members.size < 2:
                continue
            i, j = rng.choice(members, 2, replace=False)
            Jv[:, j] = Jv[:, i]
            if rng.random() < 0.5:
                lo[j], hi[j] = lo[i], hi[i]
            else:
                lo[j], hi[j] = hi[i], 2 * hi[i] - lo[i]
        Jv[:, rng.random(V) < 0.2] = 0.0
    slo = np.bincount(grp, weights=lo, minlength=ng)
    shi = np.bincount(grp, weights=hi, minlength=ng)
    frac = rng.choice([0.0, 1.0, 0.5], ng) if on["edge_totals"] else rng.uniform(0.0, 1.0, ng)
    totals = np.where(frac == 0.0, slo, np.where(frac == 1.0, shi, slo + frac * (shi - slo)))
    half = 0.5 * (np.abs(Jv) @ (hi - lo))
    off = -(Jv @ (0.5 * (lo + hi))) + rng.uniform(-1.0, 1.0, k) * half
    if on["fixed_rows"] and k:  # rows whose sign is the same over the whole box (z = rho or 0)
        big = rng.random(k) < 0.5
        reach = np.abs(Jv[big]) @ hi + rng.uniform(0.0, 1.0, int(big.sum()))
        off[big] = np.where(rng.random(int(big.sum())) < 0.5, -1.0, 1.0) * reach
        for r in np.flatnonzero(rng.random(k) < 0.3):  # one entry, the row's value 0 at an end of its range
            v = int(rng.integers(V))
            Jv[r] = 0.0
            Jv[r, v] = -rng.uniform(0.1, 1.0)
            off[r] = -Jv[r, v] * (hi[v] if rng.random() < 0.5 else lo[v])
    rho = 1e4 if on["big_rho"] else float(rng.choice([1.0, 10.0, 1e3]))
    max_iter = int(rng.integers(0, 3)) if on["few_iter"] else 60
    return (Jv, off, rho, lo, hi, grp, totals), max_iter


def _budget_case(rng, kind):
    """A ``solve_groups`` instance shaped like the controller's: the active edges of a random
    budget (capped or not) in the trust box around its even split, the receiver or sender
    rows as groups, a sparse non-positive Jacobian, offsets in [-0.5, 1.5], rho = 1e3."""
    from rhcast.control.budget import Budget

    while True:
        n = int(rng.integers(3, 30))
        A = rng.random((n, n)) < rng.uniform(0.1, 0.5)
        np.fill_diagonal(A, False)
        A[1, 0] = True
        bud = Budget.build(A.astype(float), mu=float(rng.uniform(0.5, 3.0)), kind=kind,
                           omega_min=float(rng.choice([0.0, 0.01])))
        if rng.random() < 0.5:
            caps = np.where(rng.random(bud.n_edges) < 0.3, 0.0, rng.uniform(0.1, 2.0, bud.n_edges))
            bud = bud.capped(caps)
        act = np.flatnonzero(bud.active)
        if act.size:
            break
    E = bud.n_edges
    center = bud.even_split()
    radius = float(rng.uniform(0.05, 2.0))
    lb = np.full(E, bud.omega_min) if bud.lower is None else bud.lower
    ub = np.full(E, bud.omega_max) if bud.upper is None else bud.upper
    lo = np.maximum(lb, center - radius)[act]
    hi = np.minimum(ub, center + radius)[act]
    nodes, grp = np.unique((bud.cols if kind == "sender" else bud.rows)[act], return_inverse=True)
    totals = (bud.mu if bud.total is None else bud.total)[nodes]
    k = int(rng.integers(1, n + 1))
    jac = np.where(rng.random((k, E)) < rng.uniform(0.02, 0.2), -rng.uniform(0.0, 1.0, (k, E)), 0.0)
    return (jac[:, act], rng.uniform(-0.5, 1.5, k), 1e3, lo, hi, grp, totals)


def _dual_both(args, **kw):
    """``solve_groups`` with the kernel and on the numpy path: ``((y, it), (y, it))``."""
    from rhcast.control._dual_qp import solve_groups

    assert _jit.kernel("qp_dual") is not None
    return solve_groups(*args, **kw), on_numpy_path(solve_groups, *args, **kw)


def _assert_same_solve(fast, slow):
    (y1, it1), (y0, it0) = fast, slow
    assert it1 == it0
    assert (y1 is None) == (y0 is None)
    if y0 is not None:
        np.testing.assert_array_equal(y1, y0)


def test_dual_qp_kernel_equals_the_numpy_solver_on_every_shape():
    # ~40 instances of every shape: the same iterations, outcome and y bit for bit. Every
    # success after the first step is a trial point of the arc search that certified itself
    # (the loop's own check at the top repeats a check that point already failed)
    rng = np.random.default_rng(21)
    outcomes = {"none_at_max_iter": 0, "solved_at_0": 0, "solved_later": 0}
    for trial in range(40 * len(DUAL_SHAPES)):
        args, max_iter = _dual_case(rng, DUAL_SHAPES[trial % len(DUAL_SHAPES)])
        fast, slow = _dual_both(args, max_iter=max_iter)
        _assert_same_solve(fast, slow)
        y, it = slow
        key = "none_at_max_iter" if y is None else ("solved_at_0" if it == 0 else "solved_later")
        outcomes[key] += 1
    assert all(v >= 20 for v in outcomes.values()), outcomes


def test_dual_qp_kernel_equals_the_numpy_solver_where_the_arc_search_gives_up(monkeypatch):
    # with at most 0, 1 or 2 halvings (the module constant both paths read) many arc
    # searches find no ascent: None before max_iter, in both paths alike
    from rhcast.control import _dual_qp

    rng = np.random.default_rng(22)
    gave_up = 0
    for trial in range(90):
        monkeypatch.setattr(_dual_qp, "HALVINGS", trial % 3)
        args, _ = _dual_case(rng, DUAL_SHAPES[1 + trial % (len(DUAL_SHAPES) - 2)])
        fast, slow = _dual_both(args)
        _assert_same_solve(fast, slow)
        gave_up += slow[0] is None and slow[1] < _dual_qp.MAX_ITER
    assert gave_up >= 20


def test_dual_qp_kernel_equals_the_numpy_solver_where_the_cholesky_fails(monkeypatch):
    # a row constant over a budget row has A Pi A^T = 0 there; with a large constant its
    # rounded M1 - M2 can be negative by more than the regularisation near the solution, so
    # the factorisation fails and the step falls back to the gradient (counted on the numpy
    # path through a wrapper of its Cholesky)
    from rhcast.control import _dual_qp

    failed = []
    real = _dual_qp._cholesky_solve

    def counting(A, b):
        x = real(A, b)
        failed.append(x is None)
        return x

    monkeypatch.setattr(_dual_qp, "_cholesky_solve", counting)
    rng = np.random.default_rng(23)
    for trial in range(80):
        V = int(rng.integers(3, 12))
        c = -rng.uniform(10.0, 100.0)
        k = int(rng.integers(1, 4))
        Jv = np.vstack([np.full(V, c), rng.uniform(-1.0, 0.0, (k - 1, V))])
        totals = np.array([0.5 * V])
        off = np.concatenate([[-c * totals[0] + rng.choice([1e-12, 1e-9, 1e-7])], rng.uniform(-0.5, 0.5, k - 1)])
        args = (Jv, off, 1e3, np.zeros(V), np.ones(V), np.zeros(V, dtype=np.int64), totals)
        _assert_same_solve(*_dual_both(args, tol=[0.0, 1e-10][trial % 2]))
    assert sum(failed) >= 20 and not all(failed)


@pytest.mark.parametrize("kind", ["receiver", "sender"])
def test_dual_qp_kernel_equals_the_numpy_solver_on_controller_subproblems(kind):
    # the shapes the controller hands over: budgets from Budget.build on random graphs (most
    # rows of such instances are fixed by their range over the box: some 40 % need steps)
    rng = np.random.default_rng({"receiver": 24, "sender": 25}[kind])
    solved = 0
    for _ in range(250):
        fast, slow = _dual_both(_budget_case(rng, kind))
        _assert_same_solve(fast, slow)
        solved += slow[0] is not None and slow[1] > 0
    assert solved >= 60


def test_dual_qp_kernel_solutions_are_optimal():
    # against Clarabel through cvxpy at tight tolerances: the objective within 1e-8
    # (relative), the box exactly and the budget rows to rounding
    from rhcast.control._dual_qp import solve_groups
    from tests.control.dual_reference import objective, reference

    rng = np.random.default_rng(26)
    stepped = 0
    for trial in range(30):
        if trial % 3 == 2:
            args, _ = _dual_case(rng, DUAL_SHAPES[1 + trial % (len(DUAL_SHAPES) - 1)])
        else:
            args = _budget_case(rng, ["receiver", "sender"][trial % 2])
        Jv, off, rho, lo, hi, grp, totals = args
        y, it = solve_groups(*args)
        assert y is not None
        stepped += it > 0

        x, _ = reference(Jv, off, rho, lo, hi, grp, totals)
        ref = objective(np.clip(x, lo, hi), Jv, off, rho)
        F = objective(y, Jv, off, rho)
        assert abs(F - ref) <= 1e-8 * (1.0 + abs(ref)), (trial, F, ref)
        assert np.all(y >= lo) and np.all(y <= hi)
        np.testing.assert_allclose(np.bincount(grp, weights=y, minlength=totals.size), totals, rtol=0, atol=1e-10)
    assert stepped >= 10  # not only instances whose starting multipliers are optimal


def test_dual_qp_rejects_arrays_of_the_wrong_shape():
    # the kernel does not check its indices: the wrapper does, on both paths
    from rhcast import InputError
    from rhcast.control._dual_qp import solve_groups

    Jv, off, lo, hi = np.ones((2, 3)), np.zeros(2), np.zeros(3), np.ones(3)
    grp, totals = np.array([0, 0, 1]), np.array([1.0, 0.5])
    with pytest.raises(InputError, match="lo must have shape"):
        solve_groups(Jv, off, 1.0, lo[:2], hi, grp, totals)
    with pytest.raises(InputError, match="off must have shape"):
        solve_groups(Jv, off[:1], 1.0, lo, hi, grp, totals)
    with pytest.raises(InputError, match=r"grp must hold budget rows 0 \.\. 1; got values in \[0, 2\]"):
        solve_groups(Jv, off, 1.0, lo, hi, np.array([0, 1, 2]), totals)
    with pytest.raises(InputError, match="Jv must be a"):
        solve_groups(np.ones(3), off, 1.0, lo, hi, grp, totals)


def test_compiled_shared_columns_equal_the_numpy_pass_bit_for_bit():
    # random column ids (several edges per column, some into one receiver), node subsets,
    # rate-0 decision edges: the compiled stage record and tangent step give the numpy numbers
    rng = np.random.default_rng(600)
    try:
        for trial in range(15):
            n = int(rng.integers(2, 22))
            W = random_rates(rng, n, rng.uniform(0.1, 0.5))
            A = rng.random((n, n)) < 0.3
            np.fill_diagonal(A, False)
            rows, cols = np.nonzero(A | (W > 0))
            x0 = np.zeros(n, dtype=int)
            x0[rng.choice(n, int(rng.integers(1, max(2, n // 3))), replace=False)] = 1
            dt = float(rng.uniform(0.1, 2.0))
            nodes = None if trial % 3 else rng.choice(n, size=max(1, n // 2), replace=False)
            columns = rng.integers(0, max(1, rows.size // 2), rows.size)
            _jit.use_jit(True)
            q1, J1 = q_upper_jacobian(W, x0, dt, rows, cols, nodes=nodes, columns=columns)
            _jit.use_jit(False)
            q0, J0 = q_upper_jacobian(W, x0, dt, rows, cols, nodes=nodes, columns=columns)
            np.testing.assert_array_equal(q1, q0)
            np.testing.assert_array_equal(J1, J0)
    finally:
        _jit.use_jit(True)
