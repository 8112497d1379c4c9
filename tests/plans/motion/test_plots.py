"""Pictures of timed motions: timeline and margins write readable PNGs of the right shape."""

from types import SimpleNamespace

import matplotlib.image as mpimg
import matplotlib.pyplot as plt
import numpy as np
import pytest

from plans.motion import plots
from plans.motion.plots import _envelope, plot_motion, plot_timeline

ACTIONS = ("roll", "transit", "regrasp", "reposition", "hold", "release", "wait", "grasp")


@pytest.fixture
def figures(monkeypatch):
    """The figures the plot functions close, kept for inspection."""
    kept = []
    close = plt.close

    def keep(fig=None):
        kept.append(fig)
        close(fig)

    monkeypatch.setattr(plots.plt, "close", keep)
    return kept


def _schedule(robots=("drape", "grasp1", "grasp2"), stages=6, per_stage=40):
    """Hundreds of short entries: every robot runs through the actions in each stage."""
    rng = np.random.default_rng(0)
    out, t = [], 0.0
    for s in range(1, stages + 1):
        t_stage = t
        for r in robots:
            t = t_stage
            for k in range(per_stage):
                dt = float(rng.uniform(0.01, 2.0))
                out.append(
                    {
                        "stage": s,
                        "robot": r,
                        "action": ACTIONS[k % len(ACTIONS)],
                        "t0_s": t,
                        "t1_s": t + dt,
                    }
                )
                t += dt
        t = max(e["t1_s"] for e in out)
    return out, t


def _png(path):
    assert path.exists() and path.stat().st_size > 0
    return mpimg.imread(path)


def test_timeline_png(tmp_path):
    schedule, cycle = _schedule()
    assert len(schedule) >= 600
    p = tmp_path / "timeline.png"
    plot_timeline(schedule, cycle, str(p))
    img = _png(p)
    h, w = img.shape[:2]
    assert w / h == pytest.approx(12 / 4, rel=0.02)


def test_timeline_extra_robots_get_rows(tmp_path, figures):
    schedule, cycle = _schedule(robots=("grasp3", "drape", "grasp1", "grasp2"), stages=2)
    schedule.append({"stage": 2, "robot": "arm9", "action": "inspect", "t0_s": 1, "t1_s": 2})
    plot_timeline(schedule, cycle, tmp_path / "timeline.png")
    _png(tmp_path / "timeline.png")
    ax = figures[-1].axes[0]
    rows = [t.get_text() for t in ax.get_yticklabels()]
    assert rows == ["drape", "grasp1", "grasp2", "grasp3", "arm9"]
    assert f"{cycle:.1f} s" in ax.get_title() and f"{cycle / 60:.2f} min" in ax.get_title()


def test_timeline_empty_schedule():
    with pytest.raises(ValueError, match="schedule is empty"):
        plot_timeline([], 10.0, "unused.png")


def test_timeline_bad_entry(tmp_path):
    e = {"stage": 1, "robot": "drape", "action": "roll", "t0_s": 2.0, "t1_s": 1.0}
    with pytest.raises(ValueError, match="ends before it starts"):
        plot_timeline([e], 10.0, tmp_path / "x.png")


def test_envelope_keeps_a_single_spike():
    t = np.linspace(0.0, 10.0, 100_000)
    y = np.zeros_like(t)
    y[12_345] = 5.0
    tc, m = _envelope(t, y, bins=200)
    assert len(tc) == len(m) == 200
    # The mean over its bin of 500 samples would be 0.01.
    assert m.max() == 5.0
    assert np.count_nonzero(m) == 1
    assert abs(tc[np.argmax(m)] - t[12_345]) <= 0.5 * 10.0 / 200 + 1e-12


def test_envelope_columns_nan_and_short_series():
    t = np.linspace(0.0, 1.0, 1000)
    y = np.column_stack([np.sin(7 * t), -t])
    y[:100, 0] = np.nan  # bins 0..9 all NaN in column 0
    y[150, 0] = np.nan  # a NaN among numbers is ignored
    tc, m = _envelope(t, y, bins=100)
    assert m.shape == (100, 2)
    assert np.all(np.isnan(m[:10, 0])) and np.all(np.isfinite(m[10:, 0]))
    assert np.nanmax(m[:, 0]) == np.nanmax(y[:, 0])
    assert m[0, 1] == y[0, 1]  # the max, not the mean, of negative values
    tc, m = _envelope(t[:50], y[:50], bins=100)
    np.testing.assert_array_equal(tc, t[:50])


def _samples(n=20_000, robots=("drape", "grasp1", "grasp2")):
    t = np.arange(n) * 1e-3
    rng = np.random.default_rng(1)
    out = {}
    for k, r in enumerate(robots):
        qd = 0.3 * np.sin(np.outer(t, np.arange(1, 8)) + k) + 0.01 * rng.standard_normal((n, 7))
        qdd = 0.5 * np.cos(np.outer(t, np.arange(1, 8)) + k)
        out[r] = {"t": t, "qd": qd, "qdd": qdd}
    return out


LIMITS = SimpleNamespace(qd_max=np.full(7, 1.5), qdd_max=np.full(7, 3.0))


def test_motion_png_with_tcp(tmp_path, figures):
    s = _samples()
    s["grasp1"]["qd"][7_777, 3] = -0.82 * 1.5  # one spike sets grasp1's speed peak
    t = s["drape"]["t"]
    speed = np.where((t > 3) & (t < 15), 0.2 + 0.02 * np.sin(t), np.nan)
    s["tcp"] = {"t": t, "speed_mps": speed}
    p = tmp_path / "motion.png"
    plot_motion(s, LIMITS, 0.25, p)
    img = _png(p)
    h, w = img.shape[:2]
    fw, fh = plots._motion_figsize(3, True)
    assert w / h == pytest.approx(fw / fh, rel=0.02)
    titles = [ax.get_title() for ax in figures[-1].axes]
    assert "grasp1: max speed 0.82 of limit (J4)" in titles
    assert any("cap 250 mm/s" in x for x in titles)


def test_motion_png_without_tcp_one_robot(tmp_path):
    p = tmp_path / "motion.png"
    plot_motion(_samples(n=500, robots=("grasp2",)), LIMITS, 0.25, p)
    h, w = _png(p).shape[:2]
    fw, fh = plots._motion_figsize(1, False)
    assert w / h == pytest.approx(fw / fh, rel=0.02)


def test_motion_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="nothing to draw"):
        plot_motion({}, LIMITS, 0.25, tmp_path / "x.png")
    s = _samples(n=100, robots=("drape",))
    s["drape"]["qd"] = s["drape"]["qd"][:, :6]
    with pytest.raises(ValueError, match="expected"):
        plot_motion(s, LIMITS, 0.25, tmp_path / "x.png")
