"""The run report: one self-contained HTML page of a run folder (every picture inlined).

Sections: what was run, the time table (like the paper's Table 9), planned against executed,
roller force and heater temperature, registration, events and interventions, the laid ply
against the planned drape, the video, the plan's pictures. Missing inputs are said, not fatal.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from cell.report import figures
from cell.report import html as h
from cell.report.run_folder import RunFolder, load_npz
from cell.report.times import (
    record_times,
    robot_motions,
    state_intervals,
    step_attempts,
    time_table,
)

#: Videos up to this size are embedded in the page; larger ones stay next to it, linked.
EMBED_VIDEO_MAX_BYTES = 12_000_000
VIDEO_FILE = "run.mp4"
PLAN_PICTURES = (("drape.png", "the drape (shear)"), ("grasp.png", "the grasp plan"),
                 ("energy.png", "energy against stage"), ("layout.png", "the cell layout"),
                 ("timeline.png", "the planned timeline"), ("motion.png", "the motions"))
SECTIONS = ("run", "time table", "timeline", "force and temperature", "registration",
            "events and interventions", "ply against drape", "video", "plan pictures")  # fmt: skip


def build_report(
    folder: RunFolder, video: bool = True, progress: Callable[[str, float], None] | None = None
) -> tuple[str, dict]:
    """The report's HTML and its figures (the time table, what was missing).

    ``video`` encodes ``RUN_DIR/run.mp4`` from the recorded frames (if there are any).
    """
    say = progress or (lambda stage, frac: None)
    rec = folder.records
    times = record_times(rec)
    states = state_intervals(rec, times)
    start = next((times[i] for i, r in enumerate(rec) if r.get("what") == "started"), None)
    t0 = float(start) if start is not None else 0.0
    facts: dict = {"notes": list(folder.notes)}
    parts = [_head(folder)]
    say("report: times", 0.1)
    parts.append(_time_table(folder, rec, times, facts))
    attempts = step_attempts(rec, times)
    motions = robot_motions(rec, times, attempts)
    sched = (folder.manifest or {}).get("schedule")
    png = figures.timeline(sched, motions, attempts, states, t0)
    parts.append(_section("timeline", "Planned against executed", (
        "<p>Per robot its planned schedule (plan.json <code>schedule</code>, from the plan's "
        "0) above what it executed (the journal's <code>motion</code> records: a bar from a "
        "motion's start to the robot's next motion or the end of its step), and the steps "
        "from their intent to their done (hatched: cut by a hold). Executed times are "
        "device time from the ply's start.</p>" + h.inline_png(png, "planned against executed")
    )))
    say("report: force and temperature", 0.3)
    parts.append(_force(folder, states, t0, facts))
    parts.append(_registration(folder, rec))
    parts.append(_events(folder, rec, times, states, t0, facts))
    say("report: ply", 0.5)
    parts.append(_ply(folder, facts))
    parts.append(_video(folder, video, facts, lambda f: say("report: video", 0.5 + 0.45 * f)))
    parts.append(_plan_pictures(folder))
    notes = "".join(h.note(n) for n in facts["notes"])
    page = ("<!doctype html><html><head><meta charset='utf-8'>"
            f"<title>layup run report: {h.esc(folder.path.name)}</title>"
            f"<style>{h.STYLE}</style></head><body>"
            f"<h1>Run report: {h.esc(folder.path.name)}</h1>"
            f"<section id='missing'>{notes or '<p>Nothing is missing.</p>'}</section>"
            + "".join(parts) + "</body></html>")  # fmt: skip
    say("report: done", 1.0)
    return page, facts


def _section(key: str, title: str, body: str) -> str:
    return f"<section id='{key.replace(' ', '-')}'><h2>{h.esc(title)}</h2>{body}</section>"


def _head(folder: RunFolder) -> str:
    s, r = folder.summary or {}, folder.run
    keys = ("state", "stages_done", "stages", "steps", "steps_total", "cycle_time_s",
            "planned_cycle_time_s", "wall_s", "realtime_factor", "repairs", "camera_frames")
    info = {"config": r.get("config"), "plan": r.get("plan"), "faults": r.get("faults"),
            "script": r.get("script"), "seed": r.get("seed"),
            "emulated operator": r.get("emulated_operator"),
            **{k: s.get(k) for k in keys if k in s}}  # fmt: skip
    return _section("run", "The run", "<p>From run.json and summary.json.</p>" + h.table(info))


def _time_table(folder, rec, times, facts) -> str:
    planning = (folder.manifest or {}).get("planning_s") or {}
    reg = next((r for r in rec if r.get("what") == "registered"), None)
    reg_s = ((folder.summary or {}).get("registration") or {}).get("time_s")
    if reg_s is None and reg is not None:
        reg_s = reg.get("setup_s")
    ply = time_table(rec, times)
    rows = {"planning": sum(float(v) for v in planning.values()) if planning else None,
            "registration": reg_s,
            "layup": ply["layup"], "waiting": ply["waiting"],
            "intervention": ply["intervention"]}  # fmt: skip
    if ply["other"] > 1e-6:
        rows["other (stopped, aborted, restarting)"] = ply["other"]
    cell = sum(v for k, v in ply.items())
    total = cell + sum(v for k, v in rows.items() if k in ("planning", "registration") and v)
    facts["time_table_s"] = rows | {"cell": cell, "total": total}
    body = [[k, "not recorded" if v is None else f"{v:.1f}",
             "" if v is None else f"{v / 60:.2f}"] for k, v in rows.items()]  # fmt: skip
    body += [["ply in the cell (layup + waiting + intervention)", f"{cell:.1f}",
              f"{cell / 60:.2f}"], ["total", f"{total:.1f}", f"{total / 60:.2f}"]]
    plan_note = ", ".join(f"{k[:-2]} {float(v):.1f} s" for k, v in planning.items())
    return _section("time table", "Where the time went (like the paper's Table 9)", (
        "<p>Planning: the bundle's <code>planning_s</code> (" + h.esc(plan_note or "none")
        + "). Registration: the setup phase (camera, touch, re-plan) before the ply is loaded. "
        "Layup, waiting and intervention: device time in PackML Execute/Completing, "
        "Suspending/Suspended/Unsuspending and Holding/Held/Unholding between the ply's start "
        "and its end, from the journal's state transitions.</p>"
        + h.grid(["phase", "s", "min"], body)))


def _force(folder, states, t0, facts) -> str:
    s = folder.summary or {}
    commanded = s.get("commanded_force_n") or ((folder.manifest or {}).get("process") or {}
                                               ).get("drape_force_n")  # fmt: skip
    rows = [r for r in (folder.telemetry or []) if isinstance(r.get("t_s"), (int, float))]
    if rows:
        tt = record_times([{"t_s": r["t_s"], "wall_s": r.get("wall_s", 0)} for r in rows])
        # Telemetry's t_s is the journal's clock; both join invocations the same way.
        arr = {k: np.array([np.nan if r.get(k) is None else float(r[k]) for r in rows])
               for k in ("force_n", "heater_c", "setpoint_c")}  # fmt: skip
        png = figures.telemetry(tt, arr["force_n"], arr["heater_c"], arr["setpoint_c"],
                                commanded, states, t0)  # fmt: skip
        facts["telemetry_samples"] = len(rows)
        body = (f"<p>From telemetry.jsonl: {len(rows)} samples (the roller's contact force "
                "along its pressing axis and the heater's air temperature, read through the "
                "HAL at 5 Hz of cell time while steps run, and at every state change).</p>"
                + h.inline_png(png, "roller force and heater temperature"))
    else:
        body = h.note("No telemetry.jsonl: force and temperature against time were not "
                      "recorded for this run; the roller force per stroke from the summary "
                      "stands in, and there is no heater temperature.")
    strokes = s.get("strokes") or {}
    if strokes:
        body += ("<p>Per stroke (summary.json <code>strokes</code>: every rolling sample "
                 "after the contact builds up).</p>"
                 + h.inline_png(figures.stroke_forces(strokes, commanded), "force per stroke"))
    elif not rows:
        body += h.note("No per-stroke force either (no summary).")
    return _section("force and temperature", "Roller force and heater temperature", body)


def _registration(folder, rec) -> str:
    reg = (folder.summary or {}).get("registration")
    jr = next((r for r in rec if r.get("what") == "registered"), None)
    if reg is None and jr is None:
        return _section("registration", "Registration", h.note(
            "The run did not register the mold (--no-register, or a run before the setup "
            "phase existed)."))
    head = ["", "x mm", "y mm", "z mm", "roll deg", "pitch deg", "yaw deg"]
    keys = ("x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg")
    rows = []
    for name, key in (("camera only", "camera_only"), ("camera + touch", "estimated")):
        est = (reg or {}).get(key) or (jr.get(key) if jr else None)
        if est:
            rows.append([name] + [f"{float(est.get(k, np.nan)):.3f}" for k in keys])
    info = {"touch points": (reg or {}).get("touch_points"),
            "re-planned": (reg or jr or {}).get("replanned"),
            "time s": (reg or {}).get("time_s", (jr or {}).get("setup_s"))}  # fmt: skip
    f = folder.plan_file("registration.json")
    extra = "" if f is None else f"<p>Details: {h.esc(f)}.</p>"
    return _section("registration", "Registration", (
        "<p>The mold's measured pose against its planned one (summary.json "
        "<code>registration</code>, the journal's <code>registered</code>).</p>"
        + h.grid(head, rows) + h.table(info) + extra))


def _events(folder, rec, times, states, t0, facts) -> str:
    held = [iv for iv in states if iv.what == "Holding"]
    rows, ivs = [], []
    for i, r in enumerate(rec):
        if r.get("kind") != "event" or r.get("what") in ("state",):
            continue
        what = r["what"]
        detail = {k: v for k, v in r.items() if k not in ("seq", "kind", "wall_s", "what")}
        if what == "intervention":
            ivs.append((i, r["intervention"]))
            detail = {k: r["intervention"].get(k) for k in ("id", "kind", "step", "message")}
        rows.append([f"{times[i] - t0:.2f}", what, ", ".join(f"{k}={v}" for k, v in
                                                             detail.items())])  # fmt: skip
    trans = [[f"{iv.t0_s - t0:.2f}", iv.what, f"{iv.duration_s:.2f}"] for iv in states]
    cards = []
    for i, iv in ivs:
        t = times[i]
        ack = next((k for k in range(i, len(rec)) if rec[k].get("what") == "acknowledged"
                    and rec[k].get("intervention") == iv.get("id")), None)  # fmt: skip
        shifts = [rec[k] for k in range(i, len(rec)) if rec[k].get("what") == "shift"
                  and rec[k].get("intervention") == iv.get("id")]  # fmt: skip
        hold = next((x for x in held if x.t0_s >= t - 1e-6), None)
        if hold is not None and iv.get("t_s") is not None:
            t = hold.t0_s  # raised at the hold (its own record is placed by the wall clock)
        back = next((x for x in states if hold is not None and x.t0_s >= hold.t0_s
                     and x.what not in ("Holding", "Held", "Unholding")), None)  # fmt: skip
        if ack is not None:
            ended = f"acknowledged {times[ack] - t:.1f} s after it was raised"
        else:
            ended = "never acknowledged (the run ended or was cut while it was open)"
        if back is not None:
            ended += f"; the cell went on ({back.what}) {back.t0_s - t:.1f} s after it"
        info = {"kind": iv.get("kind"), "stage": iv.get("stage"), "step": iv.get("step"),
                "robot": iv.get("role"), "message": iv.get("message"),
                "raised at s": f"{t - t0:.2f}", "how it ended": ended,
                "grasp shifts": "; ".join(", ".join(f"{k}={v}" for k, v in s.items()
                                          if k not in ("seq", "kind", "wall_s", "what"))
                                          for s in shifts) or "none"}  # fmt: skip
        pic = ""
        ev = iv.get("evidence")
        if ev:
            p = Path(ev) if Path(ev).is_absolute() else folder.path / ev
            if not p.is_file():
                p = folder.path / "evidence" / Path(ev).name
            pic = (h.inline_png(p, f"evidence of intervention {iv.get('id')}") if p.is_file()
                   else h.note(f"its evidence picture {ev} is not in the run folder"))
        else:
            pic = "<p>No evidence picture (only the camera's check takes one).</p>"
        cards.append(f"<h3>Intervention {h.esc(iv.get('id'))}</h3>{h.table(info)}{pic}")
    facts["interventions"] = len(ivs)
    return _section("events and interventions", "Events and interventions", (
        (("".join(cards)) or "<p>No interventions.</p>")
        + "<h3>Events</h3><p>The journal's events other than state changes (time from the "
        "ply's start, s).</p>" + h.grid(["t s", "event", "detail"], rows)
        + "<h3>PackML states</h3>" + h.grid(["from s", "state", "for s"], trans)))


def _ply(folder, facts) -> str:
    laid = load_npz(folder.path / "ply_final.npz")
    plan = load_npz(folder.plan_dir / "drape.npz") if folder.plan_dir else None
    if laid is None or plan is None or laid["positions"].size == 0:
        return _section("ply against drape", "The laid ply against the planned drape", h.note(
            "No ply_final.npz (the run did not finish writing) or no drape.npz in the plan: "
            "nothing to compare."))
    nodes, stage = plan["nodes"], plan["stage"]
    intro = "<p>ply_final.npz (the emulated ply as laid, mold frame) against the bundle's " \
            "drape.npz, node by node; a node counts as laid when it is tacked to the mold.</p>"
    if laid["positions"].shape != nodes.shape:
        # A run folder from before the emulator laid the plan's own ply: it laid the mold's
        # built-in job's, whatever size the plan's was.
        from plans.drape.result import drape_job
        from plans.job import builtin_job

        mold = str((folder.manifest or {}).get("mold", {}).get("source", "")).split(":")[-1]
        try:
            _, d = drape_job(builtin_job(mold))
        except Exception as exc:  # noqa: BLE001 - say it, the rest of the report stands
            return _section("ply against drape", "The laid ply against the planned drape",
                            h.note(f"the emulated ply ({laid['positions'].shape[:2]} nodes) "
                                   f"is not the plan's ({nodes.shape[:2]}): {exc}"))
        intro = h.note(
            f"The emulated ply has {laid['positions'].shape[0]} x {laid['positions'].shape[1]} "
            f"nodes, the plan's {nodes.shape[0]} x {nodes.shape[1]}: this run's emulator laid "
            f"the built-in job's ply of mold {mold}, so it is compared with that job's drape "
            "and stages (computed here), not with the bundle's.")
        nodes, stage = d.drape.nodes, np.asarray(d.expert.stage)
    pos, tacked = laid["positions"], laid["tacked"].astype(bool)
    dev = np.linalg.norm(pos - nodes, axis=-1) * 1e3
    rows, per = [], {}
    for k in np.unique(stage):
        m = stage == k
        on = m & tacked
        per[int(k)] = {"nodes": int(m.sum()), "laid": int(on.sum()),
                       "max_mm": float(dev[on].max()) if on.any() else None}  # fmt: skip
        rows.append([int(k), int(m.sum()), int(on.sum()),
                     f"{dev[on].max():.2f}" if on.any() else "-",
                     f"{dev[on].mean():.2f}" if on.any() else "-",
                     f"{dev[m & ~tacked].max():.1f}" if (m & ~tacked).any() else "-"])
    facts["ply_stages"] = per
    png = figures.ply_against_drape(nodes, pos, tacked, stage)
    return _section("ply against drape", "The laid ply against the planned drape", (
        intro + h.grid(["stage", "nodes", "laid", "max deviation mm", "mean deviation mm",
                        "not laid: farthest from its place mm"], rows)
        + h.inline_png(png, "laid ply against planned drape")))


def _video(folder, video: bool, facts, progress) -> str:
    out = folder.path / VIDEO_FILE
    if not folder.frames:
        facts["video"] = None
        return _section("video", "Video of the emulated run", h.note(
            "No pictures of the cell were recorded for this run: no video."))
    if video:
        from cell.report.video import encode_video

        encode_video(folder.frames, out, progress=progress)
    if not out.is_file():
        facts["video"] = None
        return _section("video", "Video of the emulated run", h.note(
            "The video was not made (--no-video) and there is none from before."))
    size = out.stat().st_size
    facts["video"] = {"path": str(out), "bytes": size, "frames": len(folder.frames)}
    intro = (f"<p>{len(folder.frames)} pictures of the emulated cell, taken at a fixed rate of "
             "cell time while steps run (and at each state change), played five times "
             f"faster ({h.esc(VIDEO_FILE)}).</p>")  # fmt: skip
    if size <= EMBED_VIDEO_MAX_BYTES:
        src = h.data_uri(out.read_bytes(), "video/mp4")
        tag = f"<video controls muted width='480' src='{src}'></video>"
    else:
        tag = (f"<video controls muted width='480' src='{VIDEO_FILE}'></video>"
               + h.note(f"The video ({size / 1e6:.1f} MB) is too large to embed: it is "
                        f"{VIDEO_FILE} next to this report."))  # fmt: skip
    return _section("video", "Video of the emulated run", intro + tag)


def _plan_pictures(folder) -> str:
    parts, missing = [], []
    for name, what in PLAN_PICTURES:
        p = folder.plan_file(name)
        if p is None:
            missing.append(name)
        else:
            parts.append(f"<h3>{h.esc(what)}</h3>" + h.inline_png(p, what))
    body = (f"<p>From the bundle the run executed ({h.esc(folder.plan_dir)}).</p>"
            if folder.plan_dir else "")
    if missing:
        body += h.note("Not in the bundle: " + ", ".join(missing))
    return _section("plan pictures", "The plan", body + "".join(parts))
