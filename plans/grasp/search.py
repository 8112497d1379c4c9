"""State-space search for grasp sequences (Sec. 6.5-6.6).

Location assignment, the ordering heuristic, the anytime Algorithm 1, and the brute-force and
random baselines.

The graph has one layer per stage and one node per grasp point available in it; a node's cost
is found by a location assignment search (steepest descent over a Y/Z lattice, each step a
partial-drape solve). A grasp sequence is a path through the layers; the best path over the
evaluated nodes is a dynamic programme. Simulations run on worker processes, one per core.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from plans.drape import _kernel
from plans.drape.solver import SolveResult
from plans.errors import JobError
from plans.grasp.problem import RELEASE, GraspProblem, StageEval

YZ = tuple[float, float]
#: A node's probe states: ``(holds, stage evaluation, state)`` per location solved, the state
#: without its predictor (the solver rebuilds it where it is used).
Seeds = tuple[tuple[tuple, StageEval, SolveResult], ...]


@dataclass(frozen=True)
class Probe:
    """The ordering heuristic's look at one node: the better of two heights (PrioritizeNodes).

    Attributes:
        gp: Grasp point index (or :data:`RELEASE`).
        yz: The better start location (None for :data:`RELEASE`).
        cost: Its stage cost.
    """

    gp: int | None
    yz: YZ | None
    cost: float


@dataclass(frozen=True)
class NodeResult:
    """A node after its location assignment search.

    Attributes:
        stage: Stage (1-based).
        gp: Grasp point index, or :data:`RELEASE` (the robot holds nothing).
        yz: Chosen lattice location (Y forward/back, Z height), m; None when released.
        location: The location in the mold frame (3,), m; NaN when released.
        cost: Stage cost at the location.
        energy_j: Ply energy there, J.
        n_colliding: Colliding free particles there.
        n_tested: Free particles tested for contact.
        converged: Whether the chosen state's solve converged.
        solves: Partial-drape solves the search took.
        unconverged: Solves among them that did not converge.
        max_strain: Largest link strain of the chosen state.
    """

    stage: int
    gp: int | None
    yz: YZ | None
    location: np.ndarray
    cost: float
    energy_j: float
    n_colliding: int
    n_tested: int
    converged: bool
    solves: int
    unconverged: int
    max_strain: float = 0.0


@dataclass(frozen=True)
class Path:
    """A grasp sequence: one evaluated node per stage, and its Eq. 3 cost."""

    nodes: tuple[NodeResult, ...]
    cost: float


# --- work done on a worker ---------------------------------------------------------------------
class Worker:
    """Runs simulations and keeps the last solved state per (robot, stage, grasp point).

    One lives in each worker process of an :class:`Evaluator` (or in this one, with one
    worker); :meth:`Evaluator.map` calls its methods.
    """

    def __init__(self, problem: GraspProblem):
        self.p = problem
        self.cache: dict[tuple, SolveResult] = {}
        self.memo: dict[tuple, tuple[StageEval, SolveResult]] = {}
        self.solves = 0
        self.unconverged = 0

    def _warm(self, robot, stage: int, gp: int | None) -> SolveResult | None:
        """The last state solved for the same grasp point in the same stage, if any.

        Never another grasp point's or another stage's: a node's evaluations then depend on
        nothing but its own calls, so a plan is the same for any number of workers, brute
        force and our search price a node identically, and mirror-image grasp points of a
        symmetric mold get mirror-image states. Starting a grasp point from its neighbour's
        state saved no Newton steps (the held nodes jump a link), and a ply hanging from a
        grasp can settle in more than one equilibrium, so the neighbour's history leaked
        into the costs: on mold B two mirror-image chains differed by 1.2 %.
        """
        return self.cache.get((robot, stage, gp))

    def _eval(self, robot, stage: int, holds, warm=None) -> tuple[StageEval, SolveResult]:
        """Solve and price, warm-started from the last state of the same grasp.

        Chaining from the very last solution (not from, say, the centre of the search) lets
        the solver predict the new state from that solution's factorised Hessian, which takes
        a handful of Newton steps instead of a dozen or more. ``warm`` overrides that start
        (the probes' same height one stage before); a memoised location is never re-solved.
        """
        key = (robot, stage, tuple(holds))
        hit = self.memo.get(key)
        if hit is not None:
            # The same grasps were simulated before (a probe the search starts from, or a
            # location the descent comes back to); the solve is deterministic.
            return hit
        gp = holds[0][0] if len(holds) == 1 else None
        if warm is None:
            warm = self._warm(robot, stage, gp)
        state = self.p.solve(robot, stage, holds, warm=warm)
        self.solves += 1
        self.unconverged += not state.converged
        if state.converged:
            self.cache[(robot, stage, gp)] = state  # gp is None for both grippers together
        out = self.p.price(robot, stage, state), state
        # The memo keeps states without their factorised Hessians (a few hundred kB each);
        # only the latest state per grasp point, in the warm-start cache, needs one.
        self.memo[key] = (out[0], replace(state, predictor=None))
        return out

    def probe(
        self, robot: int, gp: int, stages: list[int], heights: list[float]
    ) -> tuple[dict[int, Probe], dict[int, Seeds], int, int]:
        """PrioritizeNodes for one grasp point: each of its stages at each height, the best kept.

        The stages run in order, each height's solve starting from the same height's state in
        the stage before (one more row conformed: the held flap barely changes). Measured on
        molds B and C, that takes 25-30 % fewer Newton steps than a cold start, which in turn
        took fewer than starting from the height below. In the first stage the lowest height
        starts cold and the others from the height below (there, 2-15 % fewer steps in all
        than cold starts on molds A, B and D).

        Starting each solve from the lower-energy of the state one stage before and the state
        at the height below took 25-53 % fewer Newton steps on molds A-E, but it is not kept:
        where the two settle in different equilibria, the continuation through the stages found
        the cheaper one every time (12 of mold C's 251 nodes, none the other way; its optimum
        rose 1.4 %). Moving the free particles by the state's first-order response (with the
        new mask's Hessian at it) instead of the harmonic spread took 11-33 % fewer Newton
        steps, but 26 of mold E's 392 nodes then settled elsewhere (18 cheaper, 8 dearer), its
        optimum rose 0.4 %, and mold A's wall time did not change.

        Returns the probes per stage, the seeds of each stage's location search (every state
        solved there, see :meth:`search`), and the solves (and unconverged ones among them).
        """
        s0, u0 = self.solves, self.unconverged
        out: dict[int, Probe] = {}
        if gp == RELEASE:
            # Letting go has no location to search: one solve per stage, each from the last.
            for stage in stages:
                warm = self._warm(robot, stage - 1, None)
                ev, _ = self._eval(robot, stage, [], warm=warm)
                out[stage] = Probe(RELEASE, None, ev.cost)
            seeds = {st: self._seeds(robot, st, [()]) for st in stages}
            return out, seeds, self.solves - s0, self.unconverged - u0
        before: dict[float, SolveResult] = {}  # each height's state one stage before
        seeds: dict[int, Seeds] = {}
        for stage in stages:
            best: tuple[Probe, SolveResult] | None = None
            tried: list[tuple] = []
            for z in heights:
                yz = self.p.heuristic_start(robot, stage, gp, z)
                tried.append(((gp, yz),))
                ev, state = self._eval(robot, stage, [(gp, yz)], warm=before.get(z))
                if state.converged:
                    before[z] = replace(state, predictor=None)  # another mask: no predictor
                else:
                    before.pop(z, None)
                if best is None or ev.cost < best[0].cost:
                    best = (Probe(gp, yz, ev.cost), state)
            assert best is not None
            out[stage] = best[0]
            seeds[stage] = self._seeds(robot, stage, tried)
        return out, seeds, self.solves - s0, self.unconverged - u0

    def _seeds(self, robot: int, stage: int, holds: list[tuple]) -> Seeds:
        """The memoised evaluations of ``holds`` in ``stage``, each once, in order."""
        keys = list(dict.fromkeys(holds))
        return tuple((h, *self.memo[(robot, stage, h)]) for h in keys)

    def _plant(self, robot: int, stage: int, gp: int, start: YZ | None, seeds: Seeds) -> None:
        """Take a node's probe states as if this worker had solved them (see :meth:`search`).

        The start's state (or, when it did not converge, the last one that did) becomes the
        grasp point's warm start; the solver rebuilds its predictor (the factorised Hessian,
        too big to send) from the state.
        """
        warm = None
        for holds, ev, state in seeds:
            self.memo[(robot, stage, holds)] = (ev, state)
            if state.converged:
                warm = state
        start_key = () if gp == RELEASE else ((gp, start),)
        hit = self.memo.get((robot, stage, start_key))
        if hit is not None and hit[1].converged:
            warm = hit[1]
        key = (robot, stage, None if gp == RELEASE else gp)
        if warm is None:
            self.cache.pop(key, None)
        else:
            self.cache[key] = warm

    def search(
        self, robot: int, stage: int, gp: int, start: YZ | None, seeds: Seeds = ()
    ) -> NodeResult:
        """Location assignment: gradient-guided descent over the Y/Z lattice from ``start``.

        ``seeds`` are the node's probe states (from :meth:`probe`, on whichever worker): the
        search takes them as its own, so it runs the same on any worker.

        At each location the analytic gradient of the energy term (the gripper's reaction,
        :meth:`GraspProblem.energy_gradient`) ranks the four lattice moves; the last successful
        move goes first (the collision term has no gradient, but its slope persists), and the
        first move that lowers the stage cost is taken. A location is final when none of its
        four neighbours is cheaper, as in steepest descent, but a move usually costs one solve
        instead of three or four. Only locations the open jaw reaches count
        (:meth:`GraspProblem.allowed`); a move into one it does not is replaced by the diagonal
        step beside it that stays reachable. Unit lattice steps: coarser steps were tried and
        cost more solves, because a long move is far from the warm start and the solve needs
        more Newton steps.
        """
        p = self.p
        if seeds:
            self._plant(robot, stage, gp, start, seeds)
        s0, u0 = self.solves, self.unconverged
        if gp == RELEASE:
            ev, _ = self._eval(robot, stage, [])
            return NodeResult(stage, RELEASE, None, p.location(RELEASE, None), ev.cost,
                              ev.energy_j, ev.n_colliding, ev.n_tested, ev.converged,
                              self.solves - s0, self.unconverged - u0, ev.max_strain)  # fmt: skip
        cur = p.snap(start)
        evals: dict[YZ, tuple[StageEval, SolveResult]] = {}
        evals[cur] = self._eval(robot, stage, [(gp, cur)])
        moves = 0
        step = p.settings.step_m
        last: YZ | None = None
        while moves < p.settings.max_local_steps:
            here_ev, here_state = evals[cur]
            dirs = [(0.0, step), (0.0, -step), (step, 0.0), (-step, 0.0)]
            grad = None
            if here_state.converged:
                grad = p.energy_gradient(here_state, [(gp, cur)])[0]
                dirs.sort(key=lambda d: grad[0] * d[0] + grad[1] * d[1])
            if last is not None:
                dirs.remove(last)
                dirs.insert(0, last)
            moved = False
            # One jaw-clearance pass for the four neighbours (memoised per location).
            nbs = [p.snap((cur[0] + d[0], cur[1] + d[1])) for d in dirs]
            p.reachable_many(gp, [nb for nb in nbs if p.in_bounds(nb)], stage)
            for d in dirs:
                nb = p.snap((cur[0] + d[0], cur[1] + d[1]))
                if nb != cur and p.in_bounds(nb) and not p.reachable(gp, nb, stage):
                    # The jaw cannot hold the point there: slide along the edge of what it
                    # can reach instead (a diagonal step), so the descent is not stopped by
                    # the first unreachable neighbour, as at the foot of a steep flank.
                    nb = self._slide(gp, stage, cur, d, grad)
                if nb == cur or not p.allowed(gp, nb, stage):
                    continue
                mv = (nb[0] - cur[0], nb[1] - cur[1])
                if grad is not None and here_ev.n_colliding == 0 and grad @ mv >= 0.0:
                    # Nothing touches here, so no move can lower the collision term, and the
                    # energy does not fall along the move (to first order): it cannot be better.
                    continue
                if nb not in evals:
                    evals[nb] = self._eval(robot, stage, [(gp, nb)])
                if evals[nb][0].cost < here_ev.cost - 1e-12:
                    cur, last, moved = nb, d, True
                    moves += 1
                    break
            if not moved:
                break
        ev, state = evals[cur]
        return NodeResult(
            stage=stage,
            gp=gp,
            yz=cur,
            location=p.location(gp, cur),
            cost=ev.cost,
            energy_j=ev.energy_j,
            n_colliding=ev.n_colliding,
            n_tested=ev.n_tested,
            converged=ev.converged,
            solves=self.solves - s0,
            unconverged=self.unconverged - u0,
            max_strain=ev.max_strain,
        )

    def _slide(self, gp: int, stage: int, cur: YZ, d: tuple[float, float], grad) -> YZ:
        """The diagonal neighbour beside the blocked move ``d`` that the jaw reaches, or cur.

        Of the two, the one the energy gradient falls along more is tried first.
        """
        p = self.p
        e = (d[1], d[0])  # the perpendicular lattice step
        cands = [(d[0] + e[0], d[1] + e[1]), (d[0] - e[0], d[1] - e[1])]
        if grad is not None:
            cands.sort(key=lambda m: grad[0] * m[0] + grad[1] * m[1])
        for m in cands:
            nb = p.snap((cur[0] + m[0], cur[1] + m[1]))
            if nb != cur and p.allowed(gp, nb, stage):
                return nb
        return cur

    def combined(
        self, stage: int, candidates: list[list[tuple[int, YZ]]]
    ) -> tuple[list, StageEval, int]:
        """Refine both grippers together on the shared ply (Fig. 17).

        Each candidate pair (the two robots' nominal grasps first, then pairs of their next
        best nodes of the stage) is simulated on the whole ply; while the best still touches
        the mold it is refined by coordinate descent of the stage cost over both locations,
        on a coarse lattice and then the fine one; a robot that lets go (:data:`RELEASE`)
        stays let go.
        """
        p = self.p
        s0 = self.solves
        evals: dict[tuple, tuple[StageEval, SolveResult]] = {}
        for holds in candidates:
            key = tuple((gp, None if gp == RELEASE else p.snap(yz)) for gp, yz in holds)
            if key not in evals:
                evals[key] = self._eval(None, stage, list(key))
        cur = list(min(evals, key=lambda k: evals[k][0].cost))
        # Refinement is for keeping the shared ply off the mold (Fig. 17): a pair that already
        # does is kept as the robots planned it.
        moves = 0
        for mult in (2, 1):
            step = mult * p.settings.step_m
            while evals[tuple(cur)][0].n_colliding and moves < p.settings.max_local_steps:
                best_key, best = tuple(cur), evals[tuple(cur)]
                for k in range(len(cur)):
                    for dy, dz in ((0.0, step), (0.0, -step), (step, 0.0), (-step, 0.0)):
                        gp, yz = cur[k]
                        if gp == RELEASE:
                            break
                        nb = p.snap((yz[0] + dy, yz[1] + dz))
                        if nb == yz or not p.allowed(gp, nb, stage):
                            continue
                        cand = list(cur)
                        cand[k] = (gp, nb)
                        key = tuple(cand)
                        if key not in evals:
                            evals[key] = self._eval(None, stage, cand)
                        if evals[key][0].cost < best[0].cost - 1e-12:
                            best_key, best = key, evals[key]
                if best_key == tuple(cur):
                    break
                cur = list(best_key)
                moves += 1
        ev, _ = evals[tuple(cur)]
        return cur, ev, self.solves - s0

    def combined_state(self, stage: int, holds: list[tuple[int, YZ]]) -> np.ndarray:
        """The combined plan's ply in ``stage`` for ``holds``, (rows, cols, 3), warm-started."""
        state = self.p.solve(None, stage, holds, warm=self._warm(None, stage, None))
        return state.positions


#: The worker of this process (each pool process has its own, made by ``_init_worker``).
_WORKER: Worker | None = None


def _init_worker(problem: GraspProblem) -> None:
    global _WORKER
    _WORKER = Worker(problem)


def _call(method: Callable[..., Any], args: tuple) -> Any:
    assert _WORKER is not None
    return method(_WORKER, *args)


class Evaluator:
    """Runs worker calls on ``workers`` processes.

    A call either carries everything it depends on (the probes, and the location searches
    with their seeds: :meth:`map` with ``any_worker``), and then goes to whichever worker is
    free, or it builds on an earlier call's warm starts (the combined plan's states), and then
    its routing key sends it to the same worker every time. Either way a plan is the same
    from run to run and for any number of workers.
    """

    def __init__(self, problem: GraspProblem, workers: int | None = None):
        n = workers if workers is not None else min(2, os.cpu_count() or 1)
        self.n = max(1, int(n))
        self.problem = problem
        self._local: Worker | None = None
        self._pools: list[ProcessPoolExecutor] = []
        if self.n == 1 or "fork" not in mp.get_all_start_methods():
            self.n = 1
            self._local = Worker(problem)
        else:
            _kernel.warm_up()  # the forked workers inherit the solver's machine code
            ctx = mp.get_context("fork")
            # A forked worker inherits its initializer's arguments: the problem is never
            # pickled.
            self._pools = [
                ProcessPoolExecutor(
                    1, mp_context=ctx, initializer=_init_worker, initargs=(problem,)
                )  # fmt: skip
                for _ in range(self.n)
            ]

    def map(
        self, calls: list[tuple[int, Callable[..., Any], tuple]], any_worker: bool = False
    ) -> list:
        """Run ``(routing key, Worker method, args)`` calls; results in the same order.

        With ``any_worker`` the keys are ignored: each call goes, in order, to the first
        worker that is free (put the longest calls first).
        """
        if self._local is not None:
            return [m(self._local, *a) for _, m, a in calls]
        if not any_worker:
            futures = [self._pools[s % self.n].submit(_call, m, a) for s, m, a in calls]
            return [f.result() for f in futures]
        results: list = [None] * len(calls)
        running: dict[Future, tuple[int, int]] = {}  # future -> (call index, worker)
        todo = iter(enumerate(calls))
        idle = list(range(self.n))
        while True:
            while idle:
                nxt = next(todo, None)
                if nxt is None:
                    break
                i, (_, m, a) = nxt
                w = idle.pop(0)
                running[self._pools[w].submit(_call, m, a)] = (i, w)
            if not running:
                return results
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for f in done:
                i, w = running.pop(f)
                results[i] = f.result()
                idle.append(w)

    def close(self) -> None:
        """Stop the workers."""
        for pool in self._pools:
            pool.shutdown(wait=True, cancel_futures=True)
        self._pools = []

    def __enter__(self) -> Evaluator:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --- paths -----------------------------------------------------------------------------------
def best_path(problem: GraspProblem, evaluated: dict[int, dict[int, NodeResult]]) -> Path:
    """Shortest path through the layers of evaluated nodes (node costs plus regrasp costs)."""
    stages = sorted(evaluated)
    prev: list[tuple[float, tuple[NodeResult, ...]]] = []
    for s in stages:
        layer = list(evaluated[s].values())
        cur = []
        for node in layer:
            if not prev:
                cur.append((node.cost, (node,)))
                continue
            cands = [
                (c + problem.transition_cost(seq[-1].location, node.location), seq)
                for c, seq in prev
            ]
            c, seq = min(cands, key=lambda t: t[0])
            cur.append((c + node.cost, seq + (node,)))
        prev = cur
    cost, seq = min(prev, key=lambda t: t[0])
    return Path(seq, cost)


def path_cost(problem: GraspProblem, nodes: list[NodeResult]) -> float:
    """Eq. 3 cost of a given sequence."""
    c = sum(n.cost for n in nodes)
    c += sum(
        problem.transition_cost(a.location, b.location)
        for a, b in zip(nodes, nodes[1:], strict=False)
    )
    return c


@dataclass
class RobotSearch:
    """The outcome of planning one robot.

    Attributes:
        robot: 0 (grasp1) or 1 (grasp2).
        method: ``ours``, ``brute_force`` or ``random``.
        path: The best grasp sequence found.
        initial_cost: Cost of the first complete path.
        nodes_total: Nodes in the graph (grasp points summed over stages).
        nodes_evaluated: Nodes given a location assignment search.
        solves: Partial-drape solves, all phases.
        unconverged: Solves that did not converge.
        time_s: Wall time, s.
        stop_reason: Why the anytime loop stopped.
        history: ``(time_s, cost)`` each time the path improved.
        probes: The ordering heuristic's results per stage.
        evaluated: Every evaluated node, per stage.
    """

    robot: int
    method: str
    path: Path
    initial_cost: float
    nodes_total: int
    nodes_evaluated: int
    solves: int
    unconverged: int
    time_s: float
    stop_reason: str
    history: list[tuple[float, float]] = field(default_factory=list)
    probes: dict[int, list[Probe]] = field(default_factory=dict, repr=False)
    evaluated: dict[int, dict[int, NodeResult]] = field(default_factory=dict, repr=False)


def _probe_all(
    problem, ev: Evaluator, robot: int
) -> tuple[dict[int, list[Probe]], dict[tuple[int, int], Seeds], int, int]:
    """PrioritizeNodes over all stages.

    Returns the probes per stage, the seeds of each node ``(stage, grasp point)``, and the
    solves (and unconverged ones among them). A grasp point's stages are one call (each
    stage's solves start from the stage before); the longest chains go first.
    """
    s = problem.settings
    heights = [f * s.max_height_m for f in s.probe_fractions]
    stages = list(range(1, problem.n_stages + 1))
    chains: dict[int, list[int]] = {}
    for st in stages:
        for gp in problem.nodes_of(robot, st):
            chains.setdefault(gp, []).append(st)
    order = sorted(chains, key=lambda g: (-len(chains[g]), -1 if g is RELEASE else g))
    out = ev.map([(0, Worker.probe, (robot, gp, chains[gp], heights)) for gp in order],
                 any_worker=True)  # fmt: skip
    by_gp = {gp: r[0] for gp, r in zip(order, out, strict=True)}
    seeds = {(st, gp): r[1][st] for gp, r in zip(order, out, strict=True) for st in r[1]}
    probes = {st: [by_gp[gp][st] for gp in problem.nodes_of(robot, st)] for st in stages}
    return probes, seeds, sum(r[2] for r in out), sum(r[3] for r in out)


def _solves(results) -> tuple[int, int]:
    return sum(r.solves for r in results), sum(r.unconverged for r in results)


def plan_robot(
    problem: GraspProblem,
    robot: int,
    evaluator: Evaluator,
    time_limit_s: float = 60.0,
    patience: int = 3,
) -> RobotSearch:
    """Our approach for one robot: PrioritizeNodes, GenInitialPath, then Algorithm 1.

    Each round evaluates the next node of every stage whose boolean is set (in parallel); a
    stage whose node did not lower the path's cost has its boolean cleared. When all are
    clear they are set again; the loop stops on the time limit, when every node has been
    evaluated, or after ``patience`` rounds of all stages without an improvement.

    Measured on molds A-E (both robots), under the strain bound and with letting go: with a
    patience of 3 the cost matches brute force; with 2 it missed by 16 % on mold A (a grasp
    point held over three stages, cheaper only in its repositions) and 2.2 % on C, for 10-60 %
    fewer nodes. Before the strain bound, 2 had been within 0.53 %.
    """
    if not time_limit_s > 0:
        raise JobError(f"time limit must be positive; got {time_limit_s:g} s")
    t0 = time.perf_counter()
    stages = list(range(1, problem.n_stages + 1))
    probes, seeds, n_probe_solves, n_probe_unconv = _probe_all(problem, evaluator, robot)
    queue = {s: sorted(probes[s], key=lambda pr: pr.cost) for s in stages}
    heuristic = {s: {pr.gp: pr for pr in probes[s]} for s in stages}
    nodes_total = sum(len(probes[s]) for s in stages)

    def search(picks: dict[int, Probe]) -> list[NodeResult]:
        calls = [
            (0, Worker.search, (robot, s, pr.gp, pr.yz, seeds[(s, pr.gp)]))
            for s, pr in picks.items()
        ]
        return evaluator.map(calls, any_worker=True)

    first = _initial_picks(problem, probes)  # GenInitialPath
    for st, pr in first.items():
        queue[st].remove(pr)
    results = search(first)
    evaluated = {s: {r.gp: r} for s, r in zip(stages, results, strict=True)}
    path = best_path(problem, evaluated)
    initial = path.cost
    history = [(time.perf_counter() - t0, path.cost)]
    solves, unconv = _solves(results)
    flags = {s: True for s in stages}
    _update_order(problem, queue, heuristic, evaluated, path)
    idle_rounds = 0
    stop = "all nodes evaluated"
    while True:
        if time.perf_counter() - t0 >= time_limit_s:
            stop = "time limit"
            break
        if not any(queue.values()):
            stop = "all nodes evaluated"
            break
        active = [s for s in stages if flags[s] and queue[s]]
        if not active:
            idle_rounds += 1
            if idle_rounds >= patience:
                stop = "no further improvement"
                break
            flags = {st: True for st in stages}
            continue
        picks = {s: queue[s].pop(0) for s in active}
        results = search(picks)
        a, b = _solves(results)
        solves, unconv = solves + a, unconv + b
        improved_any = False
        extend: set[int] = set()
        for s, res in zip(active, results, strict=True):
            evaluated[s][res.gp] = res
            new = best_path(problem, evaluated)  # UpdatePath
            if new.cost < path.cost - 1e-12:
                path = new
                flags[s] = True
                improved_any = True
                history.append((time.perf_counter() - t0, path.cost))
            else:
                flags[s] = False
                if _chain_may_pay(problem, robot, path, s, res):
                    # Cheaper than the path's node here, but the regrasps to and from it
                    # cost more: it can only pay off as a chain held over several stages,
                    # so its neighbours try the same grasp point next (UpdateOrder).
                    extend |= {s - 1, s + 1}
        for st in extend:
            if st in flags and queue[st]:
                flags[st] = True
        _update_order(problem, queue, heuristic, evaluated, path)
        if improved_any:
            idle_rounds = 0
    return RobotSearch(
        robot=robot,
        method="ours",
        path=path,
        initial_cost=initial,
        nodes_total=nodes_total,
        nodes_evaluated=sum(len(v) for v in evaluated.values()),
        solves=solves + n_probe_solves,
        unconverged=unconv + n_probe_unconv,
        time_s=time.perf_counter() - t0,
        stop_reason=stop,
        history=history,
        probes=probes,
        evaluated=evaluated,
    )


def _initial_picks(problem: GraspProblem, probes: dict[int, list[Probe]]) -> dict[int, Probe]:
    """GenInitialPath: the shortest path through the probed nodes.

    The probes' costs and locations stand in for the searched ones, so the first path
    already weighs the regrasp distances between stages, which the per-stage ranking alone
    ignores (it would jump between grasp points from stage to stage).
    """
    stages = sorted(probes)
    best: list[tuple[float, tuple[Probe, ...]]] = []
    for s in stages:
        layer = []
        for pr in probes[s]:
            loc = problem.location(pr.gp, pr.yz)
            if best:
                c, seq = min(
                    (
                        (c + problem.transition_cost(problem.location(q[-1].gp, q[-1].yz), loc), q)
                        for c, q in best
                    ),
                    key=lambda t: t[0],
                )
            else:
                c, seq = 0.0, ()
            layer.append((c + pr.cost, seq + (pr,)))
        best = layer
    _, seq = min(best, key=lambda t: t[0])
    return dict(zip(stages, seq, strict=True))


_HOLD_MARGIN = 0.05  # paths this much dearer than the best still steer the ordering


def _update_order(problem, queue, heuristic, evaluated, path: Path) -> None:
    """UpdateOrder: re-rank every stage's remaining nodes with what the evaluations taught.

    A candidate is ranked by the cost of the best path through it: the cheapest way to reach
    it over the evaluated nodes of the earlier stages, its predicted cost, and the cheapest
    way on over the evaluated nodes of the later stages (regrasp distances included). Its
    predicted cost is its probe's, corrected by the stage's best heuristic error on the nodes
    evaluated so far (the lowest ratio of searched to probed cost: optimistic, so a node
    that might improve the path is not dismissed). Ranking by the path, not the node alone,
    is what finds a grasp point that lets the robot hold on over several stages instead of
    regrasping; for the same reason the grasp points the current path holds in the
    neighbouring stages are tried first.
    """
    stages = sorted(evaluated)
    layers = {s: list(evaluated[s].values()) for s in stages}
    # fwd[s][k]: cheapest path over stages up to s ending at node k of s (its cost included);
    # bwd[s][k]: cheapest path from node k of s to the last stage (its cost included).
    fwd: dict[int, np.ndarray] = {}
    for i, s in enumerate(stages):
        own = np.array([n.cost for n in layers[s]])
        if i == 0:
            fwd[s] = own
            continue
        prev = stages[i - 1]
        t = _transitions(problem, layers[prev], [n.location for n in layers[s]])
        fwd[s] = own + (fwd[prev][:, None] + t).min(axis=0)
    bwd: dict[int, np.ndarray] = {}
    for i in range(len(stages) - 1, -1, -1):
        s = stages[i]
        own = np.array([n.cost for n in layers[s]])
        if i == len(stages) - 1:
            bwd[s] = own
            continue
        nxt = stages[i + 1]
        t = _transitions(problem, layers[nxt], [n.location for n in layers[s]])
        bwd[s] = own + (bwd[nxt][:, None] + t).min(axis=0)
    # The cheapest complete path through each evaluated node.
    through = {s: fwd[s] + bwd[s] - np.array([n.cost for n in layers[s]]) for s in stages}
    for i, s in enumerate(stages):
        if not queue[s]:
            continue
        ratios = [
            r.cost / heuristic[s][gp].cost
            for gp, r in evaluated[s].items()
            if math.isfinite(r.cost) and heuristic[s][gp].cost > 1e-12
        ]
        ratio = min(min(ratios), 1.0) if ratios else 1.0
        locs = [problem.location(pr.gp, pr.yz) for pr in queue[s]]
        score = np.array([pr.cost * ratio for pr in queue[s]])
        if i > 0:
            prev = stages[i - 1]
            score += (fwd[prev][:, None] + _transitions(problem, layers[prev], locs)).min(axis=0)
        if i < len(stages) - 1:
            nxt = stages[i + 1]
            score += (bwd[nxt][:, None] + _transitions(problem, layers[nxt], locs)).min(axis=0)
        # Holding on: the grasp points that the best path, or a path within a few per cent
        # of it, holds in a neighbouring stage go first. Keeping one grasp point over several
        # stages saves regrasps, which a node's own predicted cost does not show, and a chain
        # of such nodes only pays off once it is complete.
        held = {n.gp for n in path.nodes if abs(n.stage - s) == 1}
        for t in (s - 1, s + 1):
            if t in through:
                near = through[t] <= path.cost * (1.0 + _HOLD_MARGIN) + 1e-12
                held |= {n.gp for n, ok in zip(layers[t], near, strict=True) if ok}
                # and chains in the making: nodes cheaper than the path's own in that stage
                here = _node_cost(path, t)
                held |= {n.gp for n in layers[t] if n.cost < here - 1e-12}
        hold = np.array([pr.gp not in held for pr in queue[s]])
        order = np.lexsort((score, hold))
        queue[s] = [queue[s][k] for k in order]


def _chain_may_pay(problem, robot: int, path: Path, s: int, res: NodeResult) -> bool:
    """Whether holding ``res``'s grasp point over the stages around ``s`` could beat the path.

    Its saving over the path's node at ``s``, were it repeated over every stage the grasp
    point is available in a row, must exceed the regrasps that putting it in costs.
    """
    saving = _node_cost(path, s) - res.cost
    if saving <= 1e-12:
        return False
    by_stage = {n.stage: n for n in path.nodes}
    run = 0
    for step in (-1, 1):
        t = s + step
        while t in by_stage and res.gp in problem.nodes_of(robot, t):
            run += 1
            t += step
    extra = 0.0
    here = by_stage[s].location
    if s - 1 in by_stage:
        before = by_stage[s - 1].location
        extra += problem.transition_cost(before, res.location)
        extra -= problem.transition_cost(before, here)
    if s + 1 in by_stage:
        after = by_stage[s + 1].location
        extra += problem.transition_cost(res.location, after)
        extra -= problem.transition_cost(here, after)
    return saving * (run + 1) > extra


def _node_cost(path: Path, stage: int) -> float:
    """Cost of the path's node in ``stage``."""
    return next(n.cost for n in path.nodes if n.stage == stage)


def _transitions(problem, nodes: list[NodeResult], locs: list[np.ndarray]) -> np.ndarray:
    """Regrasp costs ``(len(nodes), len(locs))`` from evaluated nodes to locations."""
    a = np.array([n.location for n in nodes]).reshape(-1, 3)
    b = np.array(locs).reshape(-1, 3)
    return problem.transition_costs(a[:, None, :], b[None, :, :])


def brute_force(problem: GraspProblem, robot: int, evaluator: Evaluator) -> RobotSearch:
    """Baseline: every node probed and searched, and the best path over all of them.

    That path is the optimum of the discretised problem.
    """
    t0 = time.perf_counter()
    stages = list(range(1, problem.n_stages + 1))
    probes, seeds, n_probe_solves, n_probe_unconv = _probe_all(problem, evaluator, robot)
    calls = [
        (0, Worker.search, (robot, s, pr.gp, pr.yz, seeds[(s, pr.gp)]))
        for s in stages
        for pr in probes[s]
    ]
    results = evaluator.map(calls, any_worker=True)
    evaluated: dict[int, dict[int, NodeResult]] = {s: {} for s in stages}
    for r in results:
        evaluated[r.stage][r.gp] = r
    path = best_path(problem, evaluated)
    n = sum(len(v) for v in evaluated.values())
    solves, unconv = _solves(results)
    return RobotSearch(
        robot=robot,
        method="brute_force",
        path=path,
        initial_cost=path.cost,
        nodes_total=n,
        nodes_evaluated=n,
        solves=solves + n_probe_solves,
        unconverged=unconv + n_probe_unconv,
        time_s=time.perf_counter() - t0,
        stop_reason="all nodes evaluated",
        probes=probes,
        evaluated=evaluated,
    )


def random_initial_path(
    problem: GraspProblem, robot: int, evaluator: Evaluator, rng: np.random.Generator
) -> Path:
    """Baseline of Table 3: a random grasp point per stage, each given its location search.

    Never :data:`RELEASE`: the paper's random paths hold the ply throughout.
    """
    stages = list(range(1, problem.n_stages + 1))
    picks = {
        s: int(rng.choice([g for g in problem.nodes_of(robot, s) if g != RELEASE])) for s in stages
    }
    s_ = problem.settings
    calls = [
        (
            gp,
            Worker.search,
            (robot, s, gp, problem.heuristic_start(robot, s, gp, s_.max_height_m / 2.0)),
        )
        for s, gp in picks.items()
    ]
    results = evaluator.map(calls)
    return Path(tuple(results), path_cost(problem, list(results)))
