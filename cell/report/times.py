"""When things happened in a run, on one clock, from its journal: states, steps, motions.

The journal's ``t_s`` is device time since the invocation's execution manager started; a
resumed run starts it again at 0, so invocations are joined end to start. Records without a
``t_s`` (an acknowledgement, a step's intent) are placed by their ``wall_s`` between those with
one. Nothing here reads files.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: PackML states by what the time in them is for in the paper's Table 9.
INTERVENTION_STATES = frozenset({"Holding", "Held", "Unholding"})
WAITING_STATES = frozenset({"Suspending", "Suspended", "Unsuspending"})
LAYUP_STATES = frozenset({"Execute", "Completing", "Complete"})


@dataclass(frozen=True)
class Interval:
    """A span of run time, s, with what it was (a state, a step id)."""

    what: str
    t0_s: float
    t1_s: float

    @property
    def duration_s(self) -> float:
        """Its length, s."""
        return self.t1_s - self.t0_s


def record_times(records: list[dict]) -> np.ndarray:
    """Run time of every record, s (invocations joined end to start), shape (n,)."""
    n = len(records)
    out = np.full(n, np.nan)
    offset, last, start = 0.0, None, 0
    # Invocation boundaries: where the manager's clock goes back.
    bounds = []
    for i, r in enumerate(records):
        t = _t(r)
        if t is not None:
            if last is not None and t < last - 1e-6:
                bounds.append((start, i, offset))
                offset += last
                start = i
            last = t
    bounds.append((start, n, offset))
    for a, b, off in bounds:
        idx = [i for i in range(a, b) if _t(records[i]) is not None]
        if not idx:
            out[a:b] = off
            continue
        wall = np.array([float(records[i].get("wall_s", 0.0)) for i in idx])
        tt = np.array([_t(records[i]) for i in idx]) + off
        for i in range(a, b):
            t = _t(records[i])
            out[i] = t + off if t is not None else float(
                np.interp(float(records[i].get("wall_s", wall[0])), wall, tt))
    return out


def _t(r: dict) -> float | None:
    # A fault's at_s is when it is due, not when it was written: it is placed by wall time.
    if r.get("kind") == "event" and r.get("what") == "fault":
        return None
    t = r.get("t_s")
    return float(t) if isinstance(t, (int, float)) else None


def state_intervals(records: list[dict], times: np.ndarray) -> list[Interval]:
    """Each PackML state the run was in, from its transition to the next (or the end)."""
    marks = [(times[i], r["state"]) for i, r in enumerate(records)
             if r.get("kind") == "event" and r.get("what") == "state"]  # fmt: skip
    end = float(np.nanmax(times)) if len(times) else 0.0
    out = []
    for k, (t, s) in enumerate(marks):
        t1 = marks[k + 1][0] if k + 1 < len(marks) else end
        out.append(Interval(s, float(t), float(max(t1, t))))
    return out


def ply_span(records: list[dict], times: np.ndarray) -> tuple[float | None, float]:
    """``(start, end)`` of the ply's layup, s: from ``started`` to ``completed`` (or the end)."""
    start = next((times[i] for i, r in enumerate(records) if r.get("what") == "started"), None)
    end = next((times[i] for i, r in enumerate(records) if r.get("what") == "completed"),
               float(np.nanmax(times)))  # fmt: skip
    return (None if start is None else float(start)), float(end)


def time_table(records: list[dict], times: np.ndarray) -> dict[str, float]:
    """The ply's time by what it went to (layup, waiting, intervention, other), s.

    Sums the PackML states' durations between the ply's start and end; ``other`` is time in
    states of none of the three kinds (stopped, aborted, restarting).
    """
    start, end = ply_span(records, times)
    out = {"layup": 0.0, "waiting": 0.0, "intervention": 0.0, "other": 0.0}
    if start is None:
        return out
    for iv in state_intervals(records, times):
        d = max(0.0, min(iv.t1_s, end) - max(iv.t0_s, start))
        kind = ("intervention" if iv.what in INTERVENTION_STATES else "waiting"
                if iv.what in WAITING_STATES else "layup" if iv.what in LAYUP_STATES
                else "other")  # fmt: skip
        out[kind] += d
    return out


def step_attempts(records: list[dict], times: np.ndarray) -> list[Interval]:
    """Every attempt at a step: from its intent to its done, or to where the run left it."""
    out = []
    open_: dict[str, float] = {}
    for i, r in enumerate(records):
        if r.get("kind") == "intent":
            for step, t0 in open_.items():  # a new intent ends an attempt left open
                out.append(Interval(step + " (cut)", t0, float(times[i])))
            open_ = {r["step"]: float(times[i])}
        elif r.get("kind") == "done" and r.get("step") in open_:
            out.append(Interval(r["step"], open_.pop(r["step"]), float(times[i])))
        elif r.get("what") == "state" and r.get("state") not in LAYUP_STATES and open_:
            for step, t0 in open_.items():
                out.append(Interval(step + " (cut)", t0, float(times[i])))
            open_ = {}
    end = float(np.nanmax(times)) if len(times) else 0.0
    out += [Interval(step + " (cut)", t0, end) for step, t0 in open_.items()]
    return out


def robot_motions(records: list[dict], times: np.ndarray,
                  attempts: list[Interval]) -> dict[str, list[Interval]]:  # fmt: skip
    """Per robot role, each motion it began: to its next motion or the end of its step."""
    starts: dict[str, list[tuple[float, str]]] = {}
    for i, r in enumerate(records):
        if r.get("kind") == "motion":
            starts.setdefault(r["role"], []).append((float(times[i]), r["step"]))
    out: dict[str, list[Interval]] = {}
    for role, ms in starts.items():
        lst = []
        for k, (t0, step) in enumerate(ms):
            ends = [a.t1_s for a in attempts if a.t0_s <= t0 + 1e-9 <= a.t1_s + 1e-9]
            t1 = min(ends) if ends else t0
            if k + 1 < len(ms):
                t1 = min(t1, ms[k + 1][0]) if ends else ms[k + 1][0]
            lst.append(Interval(step, t0, max(t1, t0)))
        out[role] = lst
    return out
