import json

import numpy as np
import pytest

from plans.errors import InfeasibleError, LayupError
from plans.placement.anytime import anytime_search, layer1_sampler
from plans.placement.cell import (
    END_SIDES,
    GRASP_PLANNING_MARGINS_M,
    SIDES,
    SIDES_MIRRORED,
    ArmCollision,
    infeasible_message,
    layouts_after,
    place_cell,
)
from plans.placement.exact import ExactEvaluator
from plans.placement.layer1 import FeasibleSet, Layer1
from plans.placement.tasks import drape_task, placement_roller


@pytest.fixture(scope="module")
def cell(mold_d, cmap):
    job, mold, result = mold_d
    return place_cell(mold, result, cmap, time_limit_s=30.0, seed=0,
                      speed_mps=job.process.roller_speed_mps, force_n=job.process.drape_force_n,
                      keepout_m=0.45, arm_clearance_m=0.02)


def test_all_three_robots_are_verified_on_their_sides_without_overlap(cell):
    names = [r.name for r in cell.robots]
    assert names == ["drape", "grasp1", "grasp2"]
    for r in cell.robots:
        assert r.evaluation.verified and r.evaluation.solved == r.task.n_waypoints
    xy = {r.name: r.evaluation.placement.xy for r in cell.robots}
    for a in names:
        for b in names:
            if a < b:
                assert np.linalg.norm(xy[a] - xy[b]) >= 0.45
    assert cell.min_base_distance_m >= 0.45
    assert xy["drape"][1] < 0.0  # in front
    assert xy["grasp1"][0] < 0.0 < xy["grasp2"][0]  # beside the half each one holds
    assert cell.min_arm_clearance_m >= 0.02


def test_the_arm_check_sees_two_arms_in_one_place():
    from plans.robot.tools import Gripper

    col = ArmCollision(0.02)
    Q = np.zeros((1, 7))
    T = np.eye(4)
    a = (*col.mold_spheres(Gripper(), T, Q), np.array([[1, 3]]))
    T2 = np.eye(4)
    T2[0, 3] = 0.05
    b = (*col.mold_spheres(Gripper(), T2, Q), np.array([[2, 2]]))
    assert col.clearances(a, b, 2)[0] < 0.0
    assert np.isinf(col.clearances(a, b, 3)[0])  # b is not there in stage 3
    T2[0, 3] = 3.0
    far = (*col.mold_spheres(Gripper(), T2, Q), np.array([[2, 2]]))
    assert np.isinf(col.clearances(a, far, 2)[0]) or col.clearances(a, far, 2)[0] > 2.0
    assert not col.usable(a, [b], exhaustive=True)[0]
    assert col.usable(a, [far], exhaustive=True)[0]


def test_a_force_the_robot_cannot_apply_is_infeasible_naming_constraint_and_waypoints(
    mold_d, cmap
):
    job, mold, result = mold_d
    with pytest.raises(InfeasibleError, match=r"force constraint fails at every waypoint"):
        place_cell(mold, result, cmap, time_limit_s=5.0, force_n=2000.0)


def test_a_mold_beyond_reach_is_reported_with_its_waypoints_and_constraints(
    mold_d, field_d, cmap
):
    job, mold, result = mold_d
    import dataclasses

    far_paths = [dataclasses.replace(p, positions=p.positions + [4.0, 0.0, 0.0])
                 for p in result.paths[:3]]
    task = drape_task(result.paths[:3] + tuple(far_paths), field_d, placement_roller())
    ev = ExactEvaluator(task, placement_roller(), field_d)
    sampler = layer1_sampler(Layer1(task, cmap), FeasibleSet((-0.15, 0.15, -0.15, 0.15)))
    res = anytime_search(ev, sampler, time_limit_s=3.0, seed=0, workers=1)
    assert not res.accepted and res.samples_tried >= 1
    msg = infeasible_message("drape", res, task, 3.0)
    assert "no verified placement" in msg and "position" in msg
    assert "waypoint" in msg and "path 3" in msg


def test_cell_files_are_written(cell, mold_d, tmp_path):
    from plans.placement.output import plot_layout, save_joint_paths, save_placements

    _, mold, result = mold_d
    save_placements(cell, tmp_path / "p.json")
    save_joint_paths(cell, tmp_path / "q.npz")
    plot_layout(mold, result, cell, tmp_path / "l.png")
    data = json.loads((tmp_path / "p.json").read_text())
    T = np.array(data["T_mold_robot"]["drape"])
    assert np.allclose(T, cell.robot("drape").evaluation.placement.T_mold_robot)
    assert set(data["robots"]) == {"drape", "grasp1", "grasp2"}
    with np.load(tmp_path / "q.npz") as z:
        Q = z["drape_path_0"]
        assert Q.shape == (len(cell.robot("drape").task.T_mold_waypoints[0]), 7)
    assert (tmp_path / "l.png").stat().st_size > 10_000


def test_a_planned_grasp_location_on_the_mold_is_reported_before_any_search(mold_d, cmap):
    import time

    job, mold, result = mold_d
    gps = result.expert.grasp_points
    # Each robot's first grasp point, planned right on the draped surface: the open jaw's
    # lower finger would have to be inside the mold.
    plan = {"robots_plan": [
        {"stages": [{"stage": 1, "grasp_point": gps.index(gp),
                     "location_m": [float(v) for v in gp.position]}]}
        for r in (0, 1) for gp in [next(g for g in gps if g.robot == r)]
    ]}
    t = time.perf_counter()
    with pytest.raises(InfeasibleError) as info:
        place_cell(mold, result, cmap, time_limit_s=30.0, grasp_plan=plan)
    assert time.perf_counter() - t < 10.0
    msg = str(info.value)
    assert msg.startswith("grasp1: collision constraint fails at 1 of 1 grasp locations")
    assert "grasp2: collision constraint fails" in msg
    assert "location 1 (stage 1, grasp point" in msg and "finger of the open jaw" in msg


def test_grasp_cone_clearance_finds_the_best_tilt_and_what_limits_it(field_d, mold_d):
    from plans.placement.tasks import GraspLocation, grasp_task

    _, mold, _ = mold_d
    top = np.array([0.0, 0.0, float(mold.height(np.zeros((1, 2)))[0])])
    out = np.array([0.0, -1.0, 0.0])
    edge = np.array([1.0, 0.0, 0.0])
    locs = [GraspLocation(top + [0.0, 0.0, 0.0], edge, out),
            GraspLocation(top + [0.0, 0.0, 0.15], edge, out)]
    cc = grasp_task(locs, "grasp1", field_d).cone_clearance
    assert cc.best_m[0] < 0.0 and cc.part[0] == "finger of the open jaw"
    assert cc.best_m[1] > 0.05
    assert list(cc.impossible(0.003)) == [0]
    assert cc.tilts >= 50 and 0.0 < cc.slack_m < 0.002


def test_arm_rejections_name_the_stage_and_the_clearance():
    from types import SimpleNamespace

    from plans.placement.cell import arm_rejection_message

    placed = [SimpleNamespace(name="drape")]
    msg = arm_rejection_message("grasp1", [(3, 0.019), (3, 0.012), (5, -0.08)], placed, 0.02)
    assert msg.startswith("grasp1: 3 samples solved every waypoint but failed the arm-arm")
    assert "most often 3 (2 samples)" in msg and "kept 19 mm" in msg and "(needs 20 mm)" in msg
    msg = arm_rejection_message("grasp2", [(5, -0.08)], placed, 0.02)
    assert "no clearance (80 mm overlap)" in msg


def test_sides_stay_in_front_for_mold_d_and_turn_for_paths_only_reachable_from_behind(
    small_task, field_d, box_d, cmap
):
    import dataclasses

    from plans.placement.cell import SIDES, SIDES_MIRRORED, choose_sides

    assert choose_sides(small_task, cmap, field_d, box_d) is SIDES
    # The same strokes moved 0.6 m behind the mold: a base in front cannot reach them.
    far = dataclasses.replace(
        small_task,
        T_mold_flange_options=small_task.T_mold_flange_options + _shift(0.6),
        T_mold_flange_any=small_task.T_mold_flange_any + _shift(0.6),
    )
    assert choose_sides(far, cmap, None, box_d) is SIDES_MIRRORED


def _shift(dy):
    T = np.zeros((4, 4))
    T[1, 3] = dy
    return T


def test_tool_arm_clearance_bounds_every_configuration_and_sees_an_arm_in_the_way(field_d, mold_d):
    from plans.placement.cell import tool_arm_clearance
    from plans.placement.tasks import GraspLocation, grasp_task
    from plans.robot.tcp_assignment import flange_poses
    from plans.robot.tools import Gripper

    _, mold, _ = mold_d
    top = np.array([0.0, 0.0, float(mold.height(np.zeros((1, 2)))[0])]) + [0.0, 0.0, 0.12]
    edge, out = np.array([1.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0])
    far = top + [0.3, 0.0, 0.0]
    locs = [GraspLocation(top, edge, out, (2, 2)), GraspLocation(far, edge, out, (2, 2))]
    task = grasp_task(locs, "grasp1", field_d, neighbourhood_m=0.0)
    # Another arm: one sphere of 5 cm at the first location, used in stage 2 only.
    arm = (np.array([[top]]), np.array([0.05]), np.array([[2, 2]]))
    best, slack = tool_arm_clearance(task, Gripper(), [arm])
    assert best[0] < -0.02  # the gripper holds the ply inside it at every tilt
    assert best[1] > 0.1
    assert 0.0 < slack < 0.002
    # an upper bound of what any one tilt keeps (here the cone's centre and one edge)
    ts = Gripper().spheres()
    for tilt in (0.0, task.cone_rad):
        T_f = flange_poses(task.T_mold_waypoints[0][1:], task.T_flange_tcp[0][1:], np.array([tilt]))
        c = T_f.reshape(4, 4)[:3, :3] @ ts.centers_flange.T
        c = c.T + T_f.reshape(4, 4)[:3, 3]
        gap = float((np.linalg.norm(c - top, axis=1) - 0.05 - ts.radii).min())
        assert best[1] >= gap - 1e-12
    # in a stage the other arm is not used, nothing is in the way
    arm_later = (arm[0], arm[1], np.array([[3, 3]]))
    assert np.isinf(tool_arm_clearance(task, Gripper(), [arm_later])[0]).all()


def test_an_elbow_in_another_arms_way_is_moved_and_the_grasp_still_reached(
    cell, mold_d, field_d, cmap
):
    """clear_arms re-solves a location with its elbow clear of an arm put where it was."""
    from plans.grasp.approach import ArmKeepout
    from plans.placement.cell import clear_arms
    from plans.placement.tasks import grasp_locations, grasp_task
    from plans.robot.tools import Gripper

    _, _, result = mold_d
    # One location of grasp1's band, at the placement the cell chose for grasp1.
    task = grasp_task(grasp_locations(result, 0)[:1], "grasp1", field_d)
    evaluator = ExactEvaluator(task, Gripper(), field_d, seed=1, cmap=cmap)
    ev = evaluator.evaluate(cell.robot("grasp1").evaluation.placement)
    assert ev.verified
    col = ArmCollision(0.02)
    T = ev.placement.T_mold_robot
    Q = np.array(ev.q[0])
    c, r = col.mold_spheres(Gripper(), T, Q)
    st = task.waypoint_stages
    # Another arm: a 3 cm sphere on the elbow (link 4's first sphere), in the location's stages.
    elbow = int(np.flatnonzero(evaluator.spheres.spheres.link == 4)[0])
    arm = (c[0, elbow][None, None], np.array([0.03]), st.copy())
    assert not col.usable((c, r, st), [arm], exhaustive=True)[0]
    keep = [ArmKeepout(*arm, 0.02)]
    fixed = clear_arms(ev, evaluator, Gripper(), keep, col, True, np.random.default_rng(0))
    assert fixed is not None and fixed.verified and fixed.placement == ev.placement
    q_new = fixed.q[0][0]
    assert np.abs(q_new - Q[0]).max() > 0.1
    # The same grasp pose (within the cone), now clear of the arm in every stage.
    tcp = task.T_flange_tcp[0][0]
    T_old = evaluator.robot.kinematics(Q[0], tcp)[0]
    T_new = evaluator.robot.kinematics(q_new, tcp)[0]
    assert np.linalg.norm(T_new[:3, 3] - T_old[:3, 3]) < 2e-3
    assert abs(T_new[:3, 1] @ T_old[:3, 1]) > 0.999  # the jaw still along the edge
    c_new, _ = col.mold_spheres(Gripper(), T, fixed.q[0])
    assert col.usable((c_new, r, st), [arm], exhaustive=True)[0]


def test_accept_may_hand_back_another_evaluation_of_the_same_placement(small_task, field_d, box_d,
                                                                      cmap):
    import dataclasses

    from plans.errors import LayupError
    from plans.placement.types import Placement

    ev = ExactEvaluator(small_task, placement_roller(), field_d, seed=0, cmap=cmap)
    sampler = layer1_sampler(Layer1(small_task, cmap, field=field_d), FeasibleSet(box_d))
    seen = []

    def swap(e):
        seen.append(e)
        return dataclasses.replace(e, time_s=e.time_s + 1.0)

    res = anytime_search(ev, sampler, 20.0, seed=0, workers=1, accept=swap)
    assert res.accepted and res.best is not seen[-1]
    assert res.best.time_s == seen[-1].time_s + 1.0
    assert res.evaluations[-1] is res.best
    elsewhere = Placement(9.0, 9.0, 0.0)
    with pytest.raises(LayupError, match="another"):
        anytime_search(ev, sampler, 20.0, seed=0, workers=1,
                       accept=lambda e: dataclasses.replace(e, placement=elsewhere))


@pytest.mark.slow
def test_grasps_planned_around_the_draping_arm_give_a_verified_cell(cmap):
    """The draping robot first, the grasp plan around its arm, the grasping robots for it."""
    from plans.drape.result import drape_job
    from plans.grasp.plan import grasp_planner
    from plans.job import builtin_job

    job = builtin_job("A")
    mold, result = drape_job(job)
    planner = grasp_planner(result, mold.distance_field(), job.material, time_limit_s=10.0)
    cell = place_cell(mold, result, cmap, time_limit_s=30.0, seed=0,
                      speed_mps=job.process.roller_speed_mps, force_n=job.process.drape_force_n,
                      grasp_planner=planner)  # fmt: skip
    assert all(r.evaluation.verified for r in cell.robots)
    assert cell.min_arm_clearance_m >= 0.02
    problem, plan = cell.grasp
    assert problem.keepout is not None
    doc = plan.to_json(problem)
    for k, name in enumerate(("grasp1", "grasp2")):
        # Stages after the robot let go of the ply have no location to reach.
        stages = [s for s in doc["robots_plan"][k]["stages"] if s["location_m"] is not None]
        task = cell.robot(name).task
        # The grasping robot reached exactly the planned locations, one per stage held ...
        np.testing.assert_allclose(task.T_mold_waypoints[0][:, :3, 3],
                                   [s["location_m"] for s in stages], atol=1e-12)  # fmt: skip
        # ... each one where the open jaw clears the mold and the draping arm in its stage.
        for s in stages:
            gp, stage = int(s["grasp_point"]), int(s["stage"])
            loc = np.asarray(s["location_m"])
            f = problem._frames[gp]
            assert problem.jaw.reachable(loc[None], f[None, :, 0], f[None, :, 1],
                                         keepout=problem.keepout, stage=stage)[0]  # fmt: skip
    with pytest.raises(LayupError, match="not both"):
        place_cell(mold, result, cmap, grasp_plan=doc, grasp_planner=planner)


def _split(c1, c2):
    """A drape result whose grasping robots' grasp points are centred at c1 and c2 (x, y)."""
    from types import SimpleNamespace

    gps = [SimpleNamespace(robot=r, position=np.array([*c, 0.1])) for r, c in ((0, c1), (1, c2))]
    return SimpleNamespace(expert=SimpleNamespace(grasp_points=gps))


def test_a_front_back_split_also_tries_the_grasping_robot_at_the_end():
    # Left/right halves (molds A, C, D, F): the default layouts only.
    assert layouts_after(SIDES, _split((-0.2, 0.0), (0.2, 0.01))) == [SIDES]
    # Front/back halves (B, E): the front half's robot at the -x end when the draping robot
    # stands in front, the other opposite it; with the draping robot behind, the back
    # half's robot at the end and the front half's in front.
    front_back = _split((0.0, -0.1), (0.01, 0.1))
    assert layouts_after(SIDES, front_back) == [SIDES, END_SIDES]
    behind = layouts_after(SIDES_MIRRORED, front_back)[1]
    assert behind == {"drape": SIDES_MIRRORED["drape"], "grasp1": -np.pi / 2, "grasp2": np.pi}
    # grasp1 holding the back half: the roles follow the halves, not the names.
    swapped = layouts_after(SIDES, _split((0.0, 0.1), (0.0, -0.1)))[1]
    assert swapped == {"drape": SIDES["drape"], "grasp1": np.pi / 2, "grasp2": np.pi}


def test_a_grasp_planner_that_fails_is_asked_again_with_a_wider_keepout_then_mirrored(
    cmap, mold_d
):
    job, mold, result = mold_d
    asked = []

    def planner(keepout, sides):
        asked.append((round(float(np.degrees(sides[0]))), round(float(np.degrees(sides[1]))),
                      keepout.clearance_m))  # fmt: skip
        raise InfeasibleError(f"no grasps clear by {keepout.clearance_m * 1e3:.0f} mm")

    with pytest.raises(InfeasibleError) as err:
        place_cell(mold, result, cmap, time_limit_s=10.0, seed=0, grasp_planner=planner,
                   speed_mps=job.process.roller_speed_mps, force_n=job.process.drape_force_n)
    # Once per margin (mold D has one layout), widest last; then the same with the draping
    # robot on the other side and the grasping robots' layout mirrored.
    margins = [0.02 + m for m in GRASP_PLANNING_MARGINS_M]
    assert [a[:2] for a in asked] == [(145, 35)] * 2 + [(-145, -35)] * 2
    assert [a[2] for a in asked] == pytest.approx(margins * 2)
    msg = str(err.value)
    assert msg.startswith("no grasps clear by 25 mm [drape at -90 deg, grasp1 at 145 deg, grasp2 "
                          "at 35 deg, keep-out margin 5 mm] (placed again, failed too: drape at "
                          "-90 deg, grasp1 at 145 deg")  # fmt: skip
    assert msg.endswith("drape at 90 deg, grasp1 at -145 deg, grasp2 at -35 deg, keep-out margin "
                        "20 mm: grasp1 has no verified placement)")  # fmt: skip
