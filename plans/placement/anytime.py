"""The anytime placement loop of Sec. 7.7.2: layer-1 samples fed to layer-2 on both cores.

Each sample's paths are split into chunks the worker processes (fork) take as they free up,
so one evaluation uses every core; a sample is dropped as soon as its shared failure count
reaches the budget. It decides nothing about which robot goes where: that is
:mod:`plans.placement.cell`'s job.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from plans.errors import LayupError
from plans.placement.exact import ExactEvaluator
from plans.placement.layer1 import FeasibleSet, Layer1, Score
from plans.placement.types import Evaluation, Placement

# Set in the parent right before the pool forks; workers read their copy.
_STATE: dict = {}
_MAX_SAMPLES = 4096
#: A sample's paths go to the workers in this many chunks per worker, taken as workers free
#: up, the last paths first. Equal waypoint counts are not equal work: on mold E the second
#: half of the paths (many short strokes, each starting cold) took 1.5-3 times as long as
#: the first, and one worker idled for up to 0.9 s of a 1.4 s first sample; on mold C the
#: last sixth took 2-3 times as long as each of the first four, and started last it ran
#: alone at the end.
CHUNKS_PER_WORKER = 5
#: Samples in flight before the first result is in (two after it: one queued behind the one
#: being evaluated).
PREFETCH_FIRST = 1


def _worker_eval(
    slot: int, vector: np.ndarray, paths: list[int]
) -> tuple[Evaluation, float, float]:
    """One chunk of a sample, with its start and end on the shared monotonic clock (s)."""
    ev: ExactEvaluator = _STATE["evaluator"]
    fails = _STATE["fails"]
    budget = ev.max_failures

    def bump() -> None:
        with fails.get_lock():
            fails[slot] += 1

    t0 = time.perf_counter()
    out = ev.evaluate(
        Placement.from_vector(vector),
        paths,
        abort=lambda: fails[slot] >= budget,
        failures_so_far=lambda: fails[slot],
        report_failure=bump,
    )
    return out, t0, time.perf_counter()


def merge(
    parts: list[Evaluation],
    n_paths: int,
    order: list[list[int]],
    spans: list[tuple[float, float]] | None = None,
) -> Evaluation:
    """Join the evaluations of a sample's path chunks into one, in path order.

    ``spans`` are the chunks' ``(start, end)`` times on one clock: the sample's ``time_s``
    is then from the first start to the last end (the chunks ran on several workers, more
    than one chunk each); without them it is the longest chunk's.
    """
    q: list[np.ndarray | None] = [None] * n_paths
    variants = [0] * n_paths
    tcps: list[np.ndarray | None] = [None] * n_paths
    for ev, paths in zip(parts, order, strict=True):
        for Q, k in zip(ev.q, paths, strict=True):
            q[k] = Q
        for v, k in zip(ev.variants, paths, strict=False):
            variants[k] = v
        for T, k in zip(ev.T_flange_tcp, paths, strict=False):
            tcps[k] = T
    solved = sum(e.solved for e in parts)
    failures = tuple(f for e in parts for f in e.failures)
    total = sum(e.waypoints for e in parts)
    sig = [e.min_manipulability for e in parts if e.solved]
    return Evaluation(
        placement=parts[0].placement,
        verified=all(e.verified for e in parts) and not failures,
        solved=solved,
        waypoints=total,
        failures=failures,
        q=tuple(q),
        min_manipulability=min(sig) if sig else 0.0,
        max_joint_speed_ratio=max(e.max_joint_speed_ratio for e in parts),
        max_torque_ratio=max(e.max_torque_ratio for e in parts),
        time_s=(
            max(b for _, b in spans) - min(a for a, _ in spans)
            if spans
            else max(e.time_s for e in parts)
        ),
        variants=tuple(variants),
        T_flange_tcp=tuple(tcps) if all(t is not None for t in tcps) else (),
    )


def split_paths(evaluator: ExactEvaluator, n: int) -> list[list[int]]:
    """Split the task's paths into ``n`` contiguous chunks of about equal waypoint counts."""
    sizes = np.array([len(T) for T in evaluator.task.T_mold_waypoints])
    if n <= 1 or len(sizes) == 1:
        return [list(range(len(sizes)))]
    if not evaluator.task.continuous:
        # One group of point targets: split the points themselves is not possible here, so
        # the whole group goes to one worker.
        return [list(range(len(sizes)))]
    cum = np.cumsum(sizes)
    cuts = [int(np.searchsorted(cum, cum[-1] * k / n)) + 1 for k in range(1, n)]
    bounds = [0, *cuts, len(sizes)]
    return [list(range(a, b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]


@dataclass(frozen=True)
class SearchResult:
    """What the anytime loop found for one robot.

    Attributes:
        best: the first verified (and accepted) evaluation, else the one that solved most
            waypoints.
        accepted: whether ``best`` is verified and accepted.
        evaluations: every completed layer-2 evaluation, in completion order.
        scores: layer-1 score of each evaluated sample (None for random baseline samples).
        time_to_first_s: seconds from the start to the first verified placement (None if none).
        samples_tried: samples whose layer-2 evaluation completed.
        layer1_s: time spent generating samples (s).
        elapsed_s: total time (s).
    """

    best: Evaluation | None
    accepted: bool
    evaluations: tuple[Evaluation, ...]
    scores: tuple[Score | None, ...]
    time_to_first_s: float | None
    samples_tried: int
    layer1_s: float
    elapsed_s: float

    @property
    def verified(self) -> tuple[Evaluation, ...]:
        """The verified evaluations."""
        return tuple(e for e in self.evaluations if e.verified)


Sampler = Callable[[np.random.Generator, list[np.ndarray]], list[tuple[Placement, Score | None]]]


def layer1_sampler(layer1: Layer1, feasible: FeasibleSet, n_keep: int = 1) -> Sampler:
    """Our sampler: promising samples from the capability map (layer 1).

    One sample per call by default: the first evaluation starts after half the layer-1
    work, and the next sample is made while the workers evaluate it.
    """

    def sample(rng: np.random.Generator, avoid: list[np.ndarray]):
        return layer1.promising(feasible, rng, n_keep=n_keep, avoid=avoid)

    return sample


def random_sampler(feasible: FeasibleSet, n: int = 4) -> Sampler:
    """Baseline 1's sampler: uniform samples of the feasible set, no capability map."""

    def sample(rng: np.random.Generator, avoid: list[np.ndarray]):
        return [(Placement.from_vector(v), None) for v in feasible.sample(rng, n)]

    return sample


def default_workers() -> int:
    """One worker per core, at most two (the cell's planning PC has two)."""
    return max(1, min(2, os.cpu_count() or 1))


def anytime_search(
    evaluator: ExactEvaluator,
    sampler: Sampler,
    time_limit_s: float,
    seed: int = 0,
    workers: int | None = None,
    stop_at_first: bool = True,
    max_samples: int | None = None,
    accept: Callable[[Evaluation], bool | Evaluation] | None = None,
) -> SearchResult:
    """Feed samples to layer 2 until a placement verifies or time or samples run out.

    Args:
        evaluator: layer 2 for the robot's task.
        sampler: where samples come from (layer 1, or random for baseline 1).
        time_limit_s: wall-time limit (s); evaluations in flight at the limit are dropped.
        seed: seed of the sampler's random stream.
        workers: processes (default :func:`default_workers`); 1 runs in this process.
        stop_at_first: stop at the first verified placement that ``accept`` takes.
        max_samples: stop after this many samples were evaluated.
        accept: extra test a verified evaluation must pass to count (e.g. no collision
            with robots already placed); default: every verified one. It may also return a
            verified evaluation of the same placement (some waypoints solved otherwise, to
            pass the test), which then counts instead.

    Returns:
        The search result.
    """
    if not time_limit_s > 0.0:
        raise LayupError(f"time limit must be positive, got {time_limit_s}")
    workers = workers or default_workers()
    rng = np.random.default_rng(seed)
    accept = accept or (lambda e: True)
    t0 = time.perf_counter()
    chunks = split_paths(evaluator, workers * CHUNKS_PER_WORKER if workers > 1 else 1)
    n_paths = len(evaluator.task.T_mold_waypoints)
    limit = max_samples if max_samples is not None else _MAX_SAMPLES
    evaluations: list[Evaluation] = []
    scores: list[Score | None] = []
    layer1_s = 0.0
    first: float | None = None
    handed: list[np.ndarray] = []
    queue: list[tuple[Placement, Score | None]] = []

    def next_sample() -> tuple[Placement, Score | None] | None:
        nonlocal layer1_s
        if len(handed) >= limit:
            return None
        while not queue:
            t = time.perf_counter()
            got = sampler(rng, handed)
            layer1_s += time.perf_counter() - t
            if not got:
                return None
            queue.extend(got)
        ps = queue.pop(0)
        handed.append(ps[0].as_vector())
        return ps

    chosen: list[Evaluation] = []

    def done(ev: Evaluation) -> bool:
        nonlocal first
        evaluations.append(ev)
        got = accept(ev) if ev.verified else False
        if isinstance(got, Evaluation):
            if not got.verified or got.placement != ev.placement:
                raise LayupError(
                    "accept returned an evaluation of another placement, or an unverified one"
                )
            ev = evaluations[-1] = got
        if got:
            chosen.append(ev)
            if first is None:
                first = time.perf_counter() - t0
            return stop_at_first
        return len(evaluations) >= limit

    if workers <= 1 or "fork" not in mp.get_all_start_methods():
        while time.perf_counter() - t0 < time_limit_s:
            ps = next_sample()
            if ps is None:
                break
            scores.append(ps[1])
            if done(evaluator.evaluate(ps[0])):
                break
        return _result(evaluations, scores, chosen, first, layer1_s, t0)

    ctx = mp.get_context("fork")
    fails = ctx.Array("i", _MAX_SAMPLES)
    _STATE.update(evaluator=evaluator, fails=fails)
    pool = ctx.Pool(workers)
    try:
        inflight: dict[int, dict] = {}
        slot = 0
        stop = False
        while not stop and time.perf_counter() - t0 < time_limit_s:
            # Keep a sample queued behind the one being evaluated, from the first result on:
            # before it, making the next sample would take a core from the first evaluation.
            while len(inflight) < (2 if evaluations else PREFETCH_FIRST) and slot < _MAX_SAMPLES:
                ps = next_sample()
                if ps is None:
                    break
                v = ps[0].as_vector()
                # The last paths go out first: they were the most expensive ones on the
                # built-in molds, and a heavy chunk started last would run alone at the end.
                jobs = [pool.apply_async(_worker_eval, (slot, v, c)) for c in chunks[::-1]][::-1]
                inflight[slot] = {"jobs": jobs, "score": ps[1]}
                slot += 1
            if not inflight:
                break
            # Results are taken in the order the samples were handed out, so which placement
            # wins does not depend on which process happened to finish first.
            s = min(inflight)
            if not all(j.ready() for j in inflight[s]["jobs"]):
                time.sleep(0.002)
                continue
            d = inflight.pop(s)
            got = [j.get() for j in d["jobs"]]
            ev = merge([g[0] for g in got], n_paths, chunks, [(g[1], g[2]) for g in got])
            scores.append(d["score"])
            stop = done(ev)
    finally:
        pool.terminate()
        pool.join()
        _STATE.clear()
    return _result(evaluations, scores, chosen, first, layer1_s, t0)


def _result(evaluations, scores, chosen, first, layer1_s, t0) -> SearchResult:
    if chosen:
        best = chosen[0]
    elif evaluations:
        best = max(evaluations, key=lambda e: (e.solved, -len(e.failures)))
    else:
        best = None
    return SearchResult(
        best=best,
        accepted=bool(chosen),
        evaluations=tuple(evaluations),
        scores=tuple(scores),
        time_to_first_s=first,
        samples_tried=len(evaluations),
        layer1_s=layer1_s,
        elapsed_s=time.perf_counter() - t0,
    )
