"""A small, seeded synthetic run: the record stream a co-simulation emits, without one.

Robots move on smoothed random walks in a box with a Poisson forest; candidate links are
the pairs within the planning range, with line of sight against the tree discs and rate
``beta`` when in range and clear. Information spreads along up links by an exact Gillespie
simulation with the rates held between record times. A fake controller decides every
``dt`` (edges, omega, status, q, bounds), targets move, and per-interval desired/realised
rates are reported, then a summary. Records come out in time order, exactly as the
observer contract says (``RunInfo`` first, ``Summary`` last), and the stream is a pure
function of ``(config, seed)``.

Run as a module to write a log while reporting progress (used by the SIGKILL test):
``python -m tests.logs.synthetic OUT.mcap --n 15 --duration 60 --pace 0.2``
prints ``logged <t>`` after each record time once the logger has taken the records.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from rhcast.records import (
    DecisionRecord, Forest, Informed, IntervalRates, Links, Poses, Record, RunInfo, Summary, Targets, Transmission,
)

STATUSES = ("optimal", "relaxed", "fallback")


@dataclass(frozen=True)
class SynthConfig:
    """Size and pace of a synthetic run (metres, seconds)."""

    n: int = 15
    duration: float = 10.0
    width: float = 60.0
    height: float = 60.0
    tree_density: float = 0.02
    tree_radius: float = 0.5
    comm_range: float = 15.0
    planning_range: float = 20.0
    beta: float = 2.0
    speed: float = 1.5
    record_every: float = 0.1
    dt: float = 0.5
    robot_radius: float = 0.3
    bounds: bool = True


def _los(p: np.ndarray, q: np.ndarray, centers: np.ndarray, radius: float) -> np.ndarray:
    """Clear line of sight for segments ``p[k] -> q[k]`` against discs of ``radius``."""
    if len(centers) == 0 or len(p) == 0:
        return np.ones(len(p), dtype=bool)
    d = q - p
    dd = np.einsum("ij,ij->i", d, d)
    w = centers[None, :, :] - p[:, None, :]
    s = np.clip(np.einsum("ikj,ij->ik", w, d) / np.maximum(dd, 1e-12)[:, None], 0.0, 1.0)
    closest = p[:, None, :] + s[..., None] * d[:, None, :]
    dist2 = np.sum((closest - centers[None, :, :]) ** 2, axis=-1)
    return ~np.any(dist2 < radius**2, axis=1)


def synthetic_run(config: SynthConfig = SynthConfig(), *, seed: int = 0) -> Iterator[Record]:
    """Yield the records of one synthetic run in time order."""
    c = config
    forest_rng, place_rng, motion_rng, channel_rng, policy_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(5))
    yield RunInfo(kind="cosim", scenario="synthetic", seed=seed,
                  config={k: v for k, v in dataclasses.asdict(c).items()}, n=c.n, policy="fake-rhc")
    m = forest_rng.poisson(c.tree_density * c.width * c.height)
    centers = forest_rng.uniform([0, 0], [c.width, c.height], size=(m, 2))
    radii = np.full(m, c.tree_radius)
    yield Forest(width=c.width, height=c.height, centers=centers, radii=radii)

    pos = place_rng.uniform([0, 0], [c.width, c.height], size=(c.n, 2))
    vel = np.zeros((c.n, 2))
    targets = place_rng.uniform([0, 0], [c.width, c.height], size=(c.n, 2))
    informed = np.zeros(c.n, dtype=bool)
    informed[0] = True
    steps = int(round(c.duration / c.record_every))
    per_dt = int(round(c.dt / c.record_every))
    iu, ju = np.triu_indices(c.n, 1)
    first_times: list[float] = []
    transmissions = 0
    decision: DecisionRecord | None = None
    realised_acc: dict[tuple[int, int], float] = {}
    start_uninformed = ~informed
    slacks = []
    for k in range(steps + 1):
        t = k * c.record_every
        yield Poses(t=t, positions=pos.copy(), velocities=vel.copy())
        dist = np.hypot(*(pos[iu] - pos[ju]).T)
        cand = dist <= c.planning_range
        pairs = np.stack([iu[cand], ju[cand]], axis=1).astype(np.int64)
        d = dist[cand]
        in_range = d <= c.comm_range
        los = _los(pos[pairs[:, 0]], pos[pairs[:, 1]], centers, c.tree_radius)
        rate = np.where(in_range & los, c.beta, 0.0)
        yield Links(t=t, pairs=pairs, distance=d, in_range=in_range, los=los, rate=rate)

        if k % per_dt == 0:
            yield Informed(t=t, informed=informed.copy())
            if decision is not None:
                E = decision.edges
                realised = np.array([realised_acc.get((int(i), int(j)), 0.0) for i, j in E])
                q_pred = np.where(start_uninformed, decision.q, np.nan)
                yield IntervalRates(t0=decision.t, t1=t, edges=E, desired=decision.omega * c.dt,
                                    realised=realised, q_pred=q_pred, uninformed_at_start=start_uninformed,
                                    uninformed_at_end=~informed)
            up = pairs[in_range]
            edges = np.concatenate([up, up[:, ::-1]]).astype(np.int64).reshape(-1, 2)
            omega = c.beta * policy_rng.uniform(0.2, 1.0, size=len(edges))
            status = STATUSES[int(np.searchsorted([0.85, 0.95], policy_rng.random()))]
            slack = 0.0 if status == "optimal" else float(policy_rng.exponential(0.05))
            slacks.append(slack)
            into = np.zeros(c.n)
            if len(edges):
                np.add.at(into, edges[:, 0], omega * informed[edges[:, 1]])
            q = np.where(informed, 0.0, np.exp(-into * c.dt))
            mean = c.n - q.sum()
            spread = 0.1 * c.n * policy_rng.random()
            decision = DecisionRecord(
                t=t, edges=edges, omega=omega, status=status, slack=slack, cost=float(np.sum(omega**2)),
                iterations=int(policy_rng.integers(1, 6)), solve_time=float(policy_rng.uniform(0.005, 0.05)),
                q=q, target=np.full(c.n, 0.5), message="" if status == "optimal" else f"{status} step",
                informed_bounds=np.array([max(0.0, mean - spread), min(float(c.n), mean + spread)])
                if c.bounds else None)
            yield decision
            reached = policy_rng.random(c.n) < 0.3
            targets = np.where(reached[:, None], policy_rng.uniform([0, 0], [c.width, c.height], size=(c.n, 2)),
                               targets)
            yield Targets(t=t, targets=targets.copy(), mode=["formation" if i % 3 else "anchor" for i in range(c.n)])
            realised_acc = {}
            start_uninformed = ~informed
        if k == steps:
            break

        # realised hazard integral of the decision's edges over this record interval
        up_rate = {(int(a), int(b)): r for (a, b), r in zip(pairs, rate) if r > 0}
        if decision is not None:
            for i, j in decision.edges:
                r = up_rate.get((min(i, j), max(i, j)), 0.0)
                if r:
                    realised_acc[(int(i), int(j))] = realised_acc.get((int(i), int(j)), 0.0) + r * c.record_every

        # exact spread with rates held on (t, t + record_every)
        live = [(a, b, r) for (a, b), r in up_rate.items()]
        s = t
        while live:
            cand_links = [(i, j, r) for a, b, r in live for i, j in ((a, b), (b, a)) if not informed[i] and informed[j]]
            total = sum(r for _, _, r in cand_links)
            if total <= 0:
                break
            s += channel_rng.exponential(1.0 / total)
            if s >= t + c.record_every:
                break
            pick = channel_rng.choice(len(cand_links), p=np.array([r for *_, r in cand_links]) / total)
            i, j, _ = cand_links[pick]
            informed[i] = True
            transmissions += 1
            first_times.append(s)
            yield Transmission(t=s, receiver=int(i), sender=int(j))

        # motion: steer toward targets with noise, bounded speed, reflect at the walls
        steer = targets - pos
        steer /= np.maximum(np.linalg.norm(steer, axis=1, keepdims=True), 1e-9)
        vel = 0.7 * vel + 0.3 * c.speed * steer + motion_rng.normal(0.0, 0.2, size=vel.shape)
        speed = np.linalg.norm(vel, axis=1, keepdims=True)
        vel = np.where(speed > c.speed, vel * c.speed / np.maximum(speed, 1e-12), vel)
        pos = pos + vel * c.record_every
        for ax, hi in ((0, c.width), (1, c.height)):
            low, high = pos[:, ax] < 0, pos[:, ax] > hi
            pos[low, ax] *= -1
            pos[high, ax] = 2 * hi - pos[high, ax]
            vel[low | high, ax] *= -1

    t_end = steps * c.record_every
    frac = {}
    for f in (0.2, 0.4, 0.6, 0.8, 1.0):
        need = int(np.ceil(f * c.n)) - 1  # the source is informed at 0
        frac[f"{int(f * 100)}%"] = 0.0 if need <= 0 else (first_times[need - 1] if len(first_times) >= need else None)
    yield Summary(t=t_end, metrics={"time_to_inform": frac, "transmissions": transmissions,
                                    "informed_final": int(informed.sum()), "mean_slack": float(np.mean(slacks)),
                                    "all_informed": bool(informed.all())})


def record_times(records: list[Record]) -> list[float]:
    """Time of each record as the writer sees it (``t``, ``t1`` of intervals, 0 otherwise)."""
    out = []
    for r in records:
        out.append(r.t1 if isinstance(r, IntervalRates) else getattr(r, "t", 0.0))
    return out


def main(argv: list[str] | None = None) -> int:
    """Write a paced synthetic run to an MCAP log, printing ``logged <t>`` as it goes."""
    from rhcast.logs import McapLogger

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("out")
    ap.add_argument("--n", type=int, default=15)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pace", type=float, default=0.0, help="wall seconds per simulated second")
    args = ap.parse_args(argv)
    config = SynthConfig(n=args.n, duration=args.duration)
    with McapLogger(args.out) as log:
        for rec in synthetic_run(config, seed=args.seed):
            log(rec)
            if isinstance(rec, Poses):
                print(f"logged {rec.t!r}", flush=True)
                if args.pace:
                    time.sleep(args.pace * config.record_every)
    return 0


if __name__ == "__main__":
    sys.exit(main())
