"""A way between two joint configurations through free space: RRT-Connect, then shortcuts.

For moves whose straight joint-space line would touch the mold or another arm. It knows
nothing of robots: it takes a segment test and joint bounds, and a seeded generator, so the
same query gives the same way.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from plans.errors import InfeasibleError

Segment = Callable[[np.ndarray, np.ndarray], bool]


class _Tree:
    def __init__(self, root: np.ndarray) -> None:
        self.q = [np.asarray(root, float)]
        self.parent = [-1]

    def nearest(self, q: np.ndarray) -> int:
        d = np.abs(np.array(self.q) - q).sum(axis=1)
        return int(np.argmin(d))

    def add(self, q: np.ndarray, parent: int) -> int:
        self.q.append(q)
        self.parent.append(parent)
        return len(self.q) - 1

    def branch(self, i: int) -> list[np.ndarray]:
        out = []
        while i >= 0:
            out.append(self.q[i])
            i = self.parent[i]
        return out[::-1]


def _extend(tree: _Tree, target: np.ndarray, step: float, free: Segment) -> tuple[int, bool]:
    """Grow ``tree`` one step towards ``target``; ``(new node or -1, reached target)``."""
    i = tree.nearest(target)
    q = tree.q[i]
    d = target - q
    n = float(np.abs(d).max())
    # Shorter steps where a long one is blocked: a tree rooted in a tight spot (a roller
    # just above the mold, beside another arm) grows out of it a little at a time.
    for h in (step, step / 3, step / 9):
        reached = n <= h
        new = target if reached else q + d * (h / n)
        if free(q, new):
            return tree.add(new, i), reached
    return -1, False


def rrt_connect(
    q_start: np.ndarray,
    q_goal: np.ndarray,
    free: Segment,
    q_min: np.ndarray,
    q_max: np.ndarray,
    rng: np.random.Generator,
    step_rad: float = 0.35,
    max_iterations: int = 1500,
    shortcuts: int = 25,
) -> list[np.ndarray]:
    """A collision-free way of joint-space segments from ``q_start`` to ``q_goal``.

    RRT-Connect (Kuffner and LaValle, 2000): two trees, one from each end, each growing
    towards random configurations (and every tenth time towards the other's newest node)
    and then greedily towards the other tree, until they meet. The way found is then
    shortened by replacing stretches with straight segments where ``free`` allows.

    Args:
        q_start: where the way starts (7,), free.
        q_goal: where it ends (7,), free.
        free: whether the straight segment between two configurations is free.
        q_min: lower joint bounds of the samples (7,).
        q_max: upper joint bounds of the samples (7,).
        rng: the random generator (reproducible ways).
        step_rad: largest joint step of one extension (rad, max norm).
        max_iterations: extensions before giving up.
        shortcuts: shortcut attempts on the way found.

    Raises:
        InfeasibleError: no way within ``max_iterations``.
    """
    a, b = _Tree(q_start), _Tree(q_goal)
    if free(q_start, q_goal):
        return [np.asarray(q_start, float), np.asarray(q_goal, float)]
    for it in range(max_iterations):
        target = rng.uniform(q_min, q_max) if it % 10 else b.q[-1]
        i, _ = _extend(a, target, step_rad, free)
        if i >= 0:
            # Greedy connection of the other tree towards the new node.
            while True:
                j, reached = _extend(b, a.q[i], step_rad, free)
                if j < 0:
                    break
                if reached:
                    pa, pb = a.branch(i), b.branch(j)
                    if a.q[0] is not q_start and not np.array_equal(a.q[0], q_start):
                        pa, pb = pb, pa
                    way = pa + pb[::-1][1:]
                    return shortcut(way, free, rng, shortcuts)
        a, b = b, a
    raise InfeasibleError(f"no free way found in {max_iterations} tree extensions")


def shortcut(
    way: list[np.ndarray], free: Segment, rng: np.random.Generator, attempts: int
) -> list[np.ndarray]:
    """Shorten a way by straight segments between two of its points where they are free."""
    way = list(way)
    for _ in range(attempts):
        if len(way) < 3:
            break
        i, j = sorted(rng.choice(len(way), size=2, replace=False))
        if j - i < 2:
            continue
        if free(way[i], way[j]):
            way = way[: i + 1] + way[j:]
    return way
