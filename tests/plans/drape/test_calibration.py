"""The default material's bending calibration against a simulated cantilever test."""

from __future__ import annotations

import dataclasses
import math

import pytest

from plans.drape.calibration import (
    ASTM_D1388_ANGLE_RAD,
    calibrate_bend_scale,
    cantilever_tip_angle,
)
from plans.material import Material


def test_default_material_has_its_documented_bending_length():
    m = Material()
    # At the overhang 2 c the tip line sits at the test's 41.5 degrees.
    angle, x = cantilever_tip_angle(m, 2 * m.bending_length_m)
    assert math.degrees(angle) == pytest.approx(41.5, abs=0.5)
    # Shorter overhangs droop less, longer ones more: the bending length is where it says.
    assert cantilever_tip_angle(m, 1.6 * m.bending_length_m)[0] < ASTM_D1388_ANGLE_RAD
    assert cantilever_tip_angle(m, 2.4 * m.bending_length_m)[0] > ASTM_D1388_ANGLE_RAD
    assert 0.05 <= m.bending_length_m <= 0.08


def test_prepreg_droops_neither_like_paper_nor_like_a_plate_on_the_planner_mesh():
    m = Material()
    # On the coarse meshes the planner uses (Table 1: 15-40 mm links) the same strip still
    # droops within a few degrees of the test angle.
    for link in (0.0125, 0.025):
        angle = math.degrees(cantilever_tip_angle(m, 2 * m.bending_length_m, link_m=link)[0])
        assert 35.0 < angle < 55.0
    paper = dataclasses.replace(m, bend_energy_scale_j=m.bend_energy_scale_j / 100)
    plate = dataclasses.replace(m, bend_energy_scale_j=m.bend_energy_scale_j * 100)
    assert math.degrees(cantilever_tip_angle(paper, 0.13)[0]) > 70.0
    assert math.degrees(cantilever_tip_angle(plate, 0.13)[0]) < 5.0


def test_calibration_recovers_the_default_scale():
    m = Material()
    scale = calibrate_bend_scale(m, m.bending_length_m)
    assert scale == pytest.approx(m.bend_energy_scale_j, rel=0.01)
    stiffer = calibrate_bend_scale(m, 0.08)
    assert stiffer > scale
