"""``rhcast compare`` as a sweep: policies under a scenario, paired by seed (docs/cosim.md, docs/sweeps.md).

The comparison is a sweep of ``scenario`` trials over the shipped spec ``specs/compare.toml``
(every policy of its ``policy.kind`` axis on every seed; copy it to change the policies, the
seeds or any configuration field), run into a resumable table like any sweep. Its report is
computed from the table's rows:

- :func:`compare_spec`: the spec for some scenarios, seeds and fixed parameters;
- :func:`compare_groups`: the rows as runs, grouped by configuration (all parameters but the
  policy) and policy, in seed order;
- :func:`compare_summary`: per policy, the broadcast time at 100 % and the coverage with 95 %
  paired t intervals of the difference to the reference policy (:func:`rhcast.tools.stats.paired_t`),
  the share of complete runs, the pooled rate ratio with its spread, status counts and the
  pooled reliability table (:func:`pooled_reliability`).

A run in which someone was never informed counts with its simulated duration (``t100_bound``):
a lower bound on its broadcast time, so the means of such a policy are lower bounds too.
"""

from __future__ import annotations

from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from rhcast.errors import ConfigError
from rhcast.tools.stats import paired_t
from rhcast.tools.sweep.spec import SweepSpec, spec_from_dict

__all__ = ["SPEC_NAME", "REFERENCE", "POLICY_PARAM", "compare_spec", "run_metrics", "compare_groups",
           "compare_summary", "pooled_reliability"]

#: The shipped spec (``rhcast/tools/specs/compare.toml``).
SPEC_NAME = "compare"
#: Default reference policy (the spec's ``report.reference``).
REFERENCE = "rhc"
#: The parameter that tells the compared policies apart.
POLICY_PARAM = "policy.kind"


def compare_spec(scenarios: Sequence[str], *, seeds: Sequence[int], parameters: Mapping[str, Any] | None = None,
                 base: SweepSpec | None = None) -> SweepSpec:
    """The comparison sweep of ``scenarios``: ``base`` (default the shipped ``compare.toml``) with
    its ``scenario`` set to ``scenarios`` (a grid axis), its seeds replaced and ``parameters`` fixed.

    Raises:
        ConfigError: ``base`` is not a scenario spec with a ``policy.kind`` grid axis, or the
            result is invalid (an unknown scenario, a parameter also on a grid axis, ...).
    """
    if base is None:
        from rhcast.tools.paper_protocol import packaged_spec

        base = packaged_spec(SPEC_NAME)
    if base.trial_kind.name != "scenario":
        raise ConfigError(f"{base.source}: sweep.kind: a comparison spec runs scenario trials; got {base.kind!r}")
    if not scenarios:
        raise ConfigError("give at least one scenario")
    d = base.to_dict()
    grids = d.get("grid")
    if grids is None or "points" in d:
        raise ConfigError(f"{base.source}: a comparison spec has [grid] tables (with a {POLICY_PARAM} axis), "
                          "no [[points]]")
    for g in grids if isinstance(grids, list) else [grids]:
        if POLICY_PARAM not in g:
            raise ConfigError(f"{base.source}: grid: needs a {POLICY_PARAM} axis (the policies compared)")
        g["scenario"] = list(scenarios)
    fixed = {k: v for k, v in d.get("parameters", {}).items() if k != "scenario"}
    fixed.update(parameters or {})
    d["parameters"] = fixed
    d["sweep"]["seeds"] = [int(s) for s in seeds]
    return spec_from_dict(d, source=base.source, name=base.name)


def run_metrics(row: Mapping[str, Any]) -> dict[str, Any]:
    """One ``scenario`` trial's row as the run metrics the summary reads (``{"error": ...}`` when the
    trial failed or its world could not be built)."""
    seed, policy = int(row["seed"]), row[POLICY_PARAM]
    if row["status"] != "ok" or row.get("world_error") is not None:
        msg = row.get("world_error") or row.get("error") or "failed"
        return {"error": str(msg).splitlines()[0], "seed": seed, "policy": policy}
    rel = [{"bin": [lo, hi], "count": int(c), "predicted": q, "observed": k}
           for lo, hi, c, q, k in zip(row["rel_lo"], row["rel_hi"], row["rel_count"], row["rel_predicted"],
                                      row["rel_observed"])]
    return {
        "scenario": row["scenario"], "policy": policy, "seed": seed, "n": row["n_robots"],
        "t_inform": [row[f"t{f}"] for f in (20, 40, 60, 80, 100)], "t_end": row["t_end"],
        "complete": bool(row["complete"]), "coverage": row["coverage"],
        "rate_ratio": {"pooled": row["rate_ratio"], "p10": row["rate_p10"], "median": row["rate_median"],
                       "p90": row["rate_p90"], "n_links": row["rate_links"], "desired": row["rate_desired"],
                       "realised": row["rate_realised"]},
        "status_counts": {s: int(row[f"status_{s}"]) for s in ("optimal", "relaxed", "fallback")
                          if row[f"status_{s}"]},
        "n_transmissions": row["n_transmissions"], "reliability": rel,
        "broadcast_time": row["t100_bound"], "wall_time": row.get("wall_broadcast_seconds"),
    }


def compare_groups(spec: SweepSpec, rows: Iterable[Mapping[str, Any]]) -> dict[str, dict[str, list[dict]]]:
    """The spec's rows as runs: ``{label: {policy: [run metrics, in seed order]}}``.

    A group is one configuration but the policy; its label is the scenario, followed by the
    values of any other grid axis (``forest-formation robots.count=30``). Groups and policies
    are in spec order.
    """
    axes = list(dict.fromkeys(a for b in spec.blocks for a, _ in b.axes if a not in (POLICY_PARAM, "scenario")))
    names = [p.name for p in spec.trial_kind.params if p.name != POLICY_PARAM]
    groups: dict[tuple, dict[str, list[dict]]] = {}
    labels: dict[tuple, str] = {}
    for row in rows:
        key = tuple(row[n] for n in names)
        if key not in labels:
            labels[key] = " ".join([str(row["scenario"]), *(f"{a}={row[a]}" for a in axes)])
        groups.setdefault(key, {}).setdefault(row[POLICY_PARAM], []).append(run_metrics(row))
    return {labels[k]: {p: sorted(ms, key=lambda m: m["seed"]) for p, ms in g.items()} for k, g in groups.items()}


def pooled_reliability(runs: Iterable[Mapping[str, Any]]) -> list[dict]:
    """Sum the reliability rows of many runs (same bins): counts, mean prediction, observed share, Wilson CI."""
    from rhcast.control.realised import wilson_interval

    acc: dict[tuple, list[float]] = {}
    for m in runs:
        for r in m.get("reliability", []):
            key = tuple(r["bin"])
            a = acc.setdefault(key, [0.0, 0.0, 0.0])
            a[0] += r["count"]
            a[1] += r["predicted"] * r["count"]
            a[2] += r["observed"] * r["count"]
    out = []
    for key in sorted(acc):
        c, qs, ks = acc[key]
        lo, hi = wilson_interval(round(ks), c)
        out.append({"bin": list(key), "count": int(c), "predicted": qs / c, "observed": ks / c,
                    "ci": [float(lo), float(hi)]})
    return out


def compare_summary(runs: Mapping[str, list[dict]], *, reference: str = REFERENCE) -> dict[str, Any]:
    """Paired statistics of broadcast time (100 %) and coverage against ``reference``.

    Args:
        runs: ``{policy: [run metrics per seed, in the same seed order]}`` (:func:`compare_groups`).
        reference: the policy the others are compared with.

    Returns:
        ``reference``, ``seeds`` (pairs used), ``failed_seeds`` (seeds that failed for some
        policy: they leave the pairing) and, per policy, ``broadcast_time_mean``, ``complete``
        (share), ``diff_vs_reference`` with ``diff_ci`` (95 % paired t interval),
        ``coverage_mean``, ``coverage_diff_vs_reference`` with ``coverage_diff_ci``,
        ``rate_ratio_pooled`` (total realised over total desired hazard), ``rate_ratio_spread``
        (the median over runs of each run's per-link p10 / median / p90), ``status_counts``
        and ``reliability`` (pooled).

    Raises:
        ConfigError: ``reference`` is not one of the policies.
    """
    if reference not in runs:
        raise ConfigError(f"reference policy {reference!r} is not among the compared policies: {', '.join(runs)}")
    failed = sorted({m["seed"] for ms in runs.values() for m in ms if "error" in m})
    runs = {p: [m for m in ms if m["seed"] not in failed] for p, ms in runs.items()}
    ref = runs[reference]
    tb_ref = [m["broadcast_time"] for m in ref]
    cov_ref = [m["coverage"] for m in ref]
    out: dict[str, Any] = {"reference": reference, "seeds": len(ref), "failed_seeds": failed, "policies": {}}
    for p, ms in runs.items():
        if [m["seed"] for m in ms] != [m["seed"] for m in ref]:
            raise ConfigError(f"policy {p!r} was not run on the same seeds as {reference!r}")
        tb = [m["broadcast_time"] for m in ms]
        cov = [m["coverage"] for m in ms]
        st = paired_t(tb, tb_ref)
        sc = paired_t(cov, cov_ref)
        des = sum(m["rate_ratio"]["desired"] for m in ms)
        rea = sum(m["rate_ratio"]["realised"] for m in ms)

        def med(key):
            vals = [m["rate_ratio"][key] for m in ms if m["rate_ratio"][key] is not None]
            return float(np.median(vals)) if vals else None

        out["policies"][p] = {
            "broadcast_time_mean": st.mean_a, "complete": (sum(bool(m["complete"]) for m in ms) / len(ms) if ms else float("nan")),
            "diff_vs_reference": st.diff, "diff_ci": [st.lo, st.hi],
            "coverage_mean": sc.mean_a, "coverage_diff_vs_reference": sc.diff, "coverage_diff_ci": [sc.lo, sc.hi],
            "rate_ratio_pooled": rea / des if des > 0 else None,
            "rate_ratio_spread": {"p10": med("p10"), "median": med("median"), "p90": med("p90")},
            "status_counts": {k: sum(m["status_counts"].get(k, 0) for m in ms)
                              for k in sorted({k for m in ms for k in m["status_counts"]})},
            "reliability": pooled_reliability(ms),
        }
    return out
