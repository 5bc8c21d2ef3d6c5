"""Compiled kernels (numba) for loops that numpy runs as many small array operations.

At the sizes the controller sees (a few to a few hundred nodes), one right-hand-side
evaluation of the moment closure is some twenty numpy calls on arrays of a few dozen
entries, so a fixed-step RK4 over ``dt`` costs microseconds of interpreter overhead per
stage and almost nothing in arithmetic. The kernels here run the same arithmetic in one
compiled loop.

**Same numbers.** Every kernel performs the operations of its numpy counterpart in the same
order (elementwise ``min``/``max``/``clip``, the per-receiver sums in edge order as
``np.bincount`` adds them, the RK4 combination ``y + (h / 6) * (((k1 + 2 k2) + 2 k3) + k4)``),
with numba's default strict IEEE semantics (no ``fastmath``, no fused multiply-add), so the
results are equal bit for bit (the tests check it on random closures). They are the same
computation, only faster.

**Switching off.** ``RHCAST_NO_JIT=1`` in the environment (or :func:`use_jit` ``(False)``)
runs the numpy path, e.g. ``RHCAST_NO_JIT=1 rhcast bench controller`` for the speed-up.

**Fallback.** numba is a dependency, but it is imported only when a kernel is first called
(it costs a few tenths of a second to import), and if it cannot be imported or a kernel
cannot be compiled, the numpy path is used and :func:`jit_available` says so. Compiled code
is cached on disk (numba's ``cache=True``), so only the first process on a machine pays the
compile (about a minute for all of them on 2 cores; later processes load them in ~1 s). :func:`use_jit`
``(False)`` forces the numpy path (the tests use it to compare both).
"""

from __future__ import annotations

import os
import threading

import numpy as np

from rhcast.errors import is_interrupt

__all__ = ["jit_available", "jit_active", "use_jit", "closure_rk4", "kernel", "kernels", "warm_up"]

#: ``RHCAST_NO_JIT=1`` in the environment starts with the kernels off (the numpy path): an
#: escape hatch, and the way to time both paths with the same command.
ENV_FLAG = "RHCAST_NO_JIT"

_STATE = {"enabled": os.environ.get(ENV_FLAG, "").strip().lower() not in ("1", "true", "yes", "on"),
          "kernels": None, "failed": False, "warm": False}
_LOCK = threading.Lock()


def use_jit(enabled: bool) -> None:
    """Use the compiled kernels (``True``, the default) or the numpy path (``False``)."""
    _STATE["enabled"] = bool(enabled)


def jit_available() -> bool:
    """Whether the compiled kernels load (compiling them on first use)."""
    return _kernels() is not None


def jit_active() -> bool:
    """Whether callers get the compiled kernels now: switched on and loadable."""
    return bool(_STATE["enabled"]) and jit_available()


def _kernels():
    if _STATE["kernels"] is not None or _STATE["failed"]:
        return _STATE["kernels"]
    with _LOCK:
        if _STATE["kernels"] is None and not _STATE["failed"]:
            try:
                _STATE["kernels"] = _compile()
            except Exception as exc:  # noqa: BLE001 - no numba, or it cannot compile here: numpy path
                if is_interrupt(exc):  # a Ctrl-C during the load: not a reason to give up on them
                    raise KeyboardInterrupt from exc
                _STATE["failed"] = True
    return _STATE["kernels"]


def _compile() -> dict:
    from rhcast.comms import _jit_kernels

    return {"rk4": _jit_kernels.closure_rk4, "stage_record": _jit_kernels.stage_record,
            "packed_dep": _jit_kernels.packed_dep,
            "moved_beyond": _jit_kernels.moved_beyond, "min_disc_gap": _jit_kernels.min_disc_gap,
            "arrival_velocity": _jit_kernels.arrival_velocity, "closure_rhs_codes": _jit_kernels.closure_rhs_codes,
            "formation_parts": _jit_kernels.formation_parts, "formation_system": _jit_kernels.formation_system,
            "transmit_edges": _jit_kernels.transmit_edges,
            "settle_begin": _jit_kernels.settle_begin, "project_first": _jit_kernels.project_first,
            "qp_assemble": _jit_kernels.qp_assemble, "qp_dual": _jit_kernels.qp_dual,
            "rk4_tangent_step": _jit_kernels.rk4_tangent_step, "jac_accumulate": _jit_kernels.jac_accumulate,
            "qp_link": _jit_kernels.qp_link,
            # the separation targets' Newton loop needs numpy's BLAS symbols (else: None)
            "formation_newton": _jit_kernels.formation_newton if _jit_kernels.NUMPY_BLAS else None,
            "pair_max": _jit_kernels.pair_max, "feedback_gains": _jit_kernels.feedback_gains,
            "coverage_count": _jit_kernels.coverage_count, "table_separations": _jit_kernels.table_separations,
            "pair_index": _jit_kernels.pair_index,
            "formation_bounds": _jit_kernels.formation_bounds if _jit_kernels.NUMPY_BLAS else None,
            "observe_sums": _jit_kernels.observe_sums,
            "motion_control": _jit_kernels.motion_control, "motion_push": _jit_kernels.motion_push,
            "motion_settle": _jit_kernels.motion_settle, "project_discs": _jit_kernels.project_discs,
            "link_update": _jit_kernels.link_update,
            "gather_refresh": _jit_kernels.gather_refresh,
            "rebuild_pairs": _jit_kernels.rebuild_pairs,
            "fp_delays": _jit_kernels.fp_delays,
            "fp_search": _jit_kernels.fp_search,
            "frontier_size": _jit_kernels.frontier_size,
            "frontier_fires": _jit_kernels.frontier_fires,
            "ledger_add": _jit_kernels.ledger_add,
            "points_equal": _jit_kernels.points_equal,
            "rmc_jacobian": _jit_kernels.rmc_jacobian, "rmc_q_edges": _jit_kernels.rmc_q_edges,
            "rmc_live": _jit_kernels.rmc_live,
            "settle_step": _jit_kernels.settle_step,
            "link_step": _jit_kernels.link_step,
            "pairs_within": _jit_kernels.pairs_within,
            "topology_arrays": _jit_kernels.topology_arrays,
            "observe_feedback": _jit_kernels.observe_feedback,
            # the Newton loop inside needs numpy's BLAS symbols (else: None)
            "separation_solve": _jit_kernels.separation_solve if _jit_kernels.NUMPY_BLAS else None,
            "team_targets": _jit_kernels.team_targets,
            "link_caps": _jit_kernels.link_caps, "repair_link_capped": _jit_kernels.repair_link_capped,
            "unreached": _jit_kernels.unreached, "broyden_pattern": _jit_kernels.broyden_pattern,
            "model_merit": _jit_kernels.model_merit if _jit_kernels.NUMPY_BLAS else None,
            "rmc_q_violation": _jit_kernels.rmc_q_violation,
            "water_levels": _jit_kernels.water_levels, "state_i8": _jit_kernels.state_i8}


def closure_rk4(y0: np.ndarray, n: int, rows: np.ndarray, cols: np.ndarray, w: np.ndarray | None,
                hh: float, steps: int) -> np.ndarray | None:
    """``steps`` classical RK4 steps of length ``hh`` of the moment closure, compiled.

    The same map as ``steps`` calls of :func:`rhcast.comms.moment_closure.rk4_step` on
    ``Closure.rhs`` with the edges ``rows``/``cols`` (receiver, sender; sorted by receiver as
    the closure sums them) and rates ``w`` (``None``: unit rates), equal bit for bit.

    Returns:
        The state after the steps (unclipped, like ``rk4_step``), or ``None`` when the
        compiled kernels are off or unavailable (the caller runs its numpy loop).
    """
    if not _STATE["enabled"]:
        return None
    k = _kernels()
    if k is None:
        return None
    rows = np.ascontiguousarray(rows, dtype=np.int64)
    cols = np.ascontiguousarray(cols, dtype=np.int64)
    w = np.ones(rows.size) if w is None else np.ascontiguousarray(w, dtype=np.float64)
    return k["rk4"](np.ascontiguousarray(y0, dtype=np.float64), int(n), rows, cols, w, float(hh), int(steps))



def kernel(name: str):
    """The compiled kernel ``name`` of :mod:`rhcast.comms._jit_kernels`, or ``None`` (numpy path).

    For callers that pass their own arrays (the closure's Jacobian: ``rmc_jacobian``,
    ``rmc_q_edges``; the controller: ``rmc_live``).
    """
    k = kernels()
    return None if k is None else k[name]


def kernels() -> dict | None:
    """Every compiled kernel by name, or ``None`` (numpy path): one look-up for callers that
    use several kernels per call (the world's physics step)."""
    if not _STATE["enabled"]:
        return None
    return _kernels()


def warm_up() -> bool:
    """Load (compiling on a machine's first use) every kernel now, not at the first call.

    A controller with the ``rmc`` predictor calls this when it is built, so the time of
    loading numba (~1 s, or about a minute to compile the first time on a machine) is set-up,
    not the first decision's; later calls in the process return at once. Returns
    :func:`jit_available`.
    """
    if not _STATE["enabled"] or _kernels() is None:
        return False
    if _STATE["warm"]:  # once per process
        return True
    _STATE["warm"] = True
    from rhcast.comms.closure_sensitivity import q_upper_jacobian, q_upper_jacobian_on_edges, q_upper_on_edges

    W = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.5, 0.0]])
    q_upper_jacobian(W, [1, 0, 0], 0.5, [1, 2, 0], [0, 1, 2])
    q_upper_jacobian(W, [1, 0, 0], 0.5, [], [])
    # the controller's forms: from its edge list, and its live columns and rows
    rows, cols = np.array([1, 2], dtype=np.int64), np.array([0, 1], dtype=np.int64)
    x = np.array([True, False, False])
    w = np.array([1.0, 0.5])
    q_upper_on_edges(3, rows, cols, w, x, 0.5)
    q_upper_jacobian_on_edges(3, rows, cols, w, x, 0.5, rows, cols, nodes=np.array([1, 2]), columns=np.array([0, 1]))
    kernel("rmc_live")(rows, cols, w, np.ones(2, dtype=bool), x)
    _warm_controller_glue()
    return True


def _warm_controller_glue() -> None:
    """Load the controller's per-decision kernels with the argument types of its calls (the
    capped link bounds, repair and water levels, the state check, reachability, Broyden's
    pattern update, and the candidates' merit), so that a first decision does not load them."""
    i8 = np.array([1, 0], dtype=np.int64)  # the link 0 <-> 1: edges (0, 1), (1, 0)
    rows, cols, pair = np.array([0, 1], dtype=np.int64), np.array([1, 0], dtype=np.int64), np.array([1, 0], dtype=np.int64)
    mu, ub = np.ones(2), np.ones(2)
    index = np.array([-1, 0, 1, -1], dtype=np.int64)
    lb, ub, _ = kernel("link_caps")(index, rows, cols, ub, 2, pair, rows, cols, mu, 1.0, 0.0)
    kernel("repair_link_capped")(np.full(2, 0.5), lb, ub, pair, rows, cols, mu)
    kernel("water_levels")(rows, ub, mu, 2)
    code, x = kernel("state_i8")(i8)
    act = ub > 0
    kernel("unreached")(rows, cols, act, x)
    mask = np.ones((1, 2), dtype=bool)
    pr, pc = np.nonzero(mask)
    kernel("broyden_pattern")(np.zeros((1, 2)), np.ones(2), np.ones(1), np.ones(1), pr, pc, pr * 2 + pc)
    if kernel("model_merit") is not None:
        kernel("model_merit")(np.ones((1, 2)), np.zeros(1), np.ones(2))
    from rhcast.comms.closure_sensitivity import DEFAULT_RATE_STEP, MIN_STEPS

    kernel("rmc_q_violation")(2, rows, cols, np.ones(2), x, 0.5, DEFAULT_RATE_STEP, MIN_STEPS, np.zeros(2))
