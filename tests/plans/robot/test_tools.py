import numpy as np
import pytest

from plans.errors import LayupError
from plans.robot.tools import Gripper, Roller


def test_roller_candidates_every_10_degrees_on_the_contact_circle():
    roller = Roller(diameter_m=0.05, width_m=0.04, axle_offset_m=0.12)
    theta, T = roller.tcp_candidates()
    assert len(theta) == 19
    assert np.allclose(np.diff(np.rad2deg(theta)), 10.0)
    axle = roller.T_flange_axle[:3, 3]
    for t, Tc in zip(theta, T, strict=True):
        R = Tc[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
        radial = Tc[:3, 3] - axle
        assert np.isclose(np.linalg.norm(radial), 0.025)
        assert np.allclose(R[:, 2], radial / 0.025)  # z radially outward
        assert np.allclose(R[:, 1], [0.0, 1.0, 0.0])  # y along the axle
        assert abs(R[:, 0] @ radial) < 1e-12  # x tangential
        assert np.isclose(np.arctan2(radial[0], radial[2]), t)
    # The default TCP is straight below the axle.
    assert np.allclose(roller.T_flange_tcp[:3, 3], [0.0, 0.0, 0.145])


def test_roller_spheres_cover_the_roller_without_reaching_the_contact_line():
    roller = Roller()
    s = roller.spheres()
    axle = roller.T_flange_axle[:3, 3]
    work = s.contact
    assert work.any() and (~work).any()
    # The working surface stops short of the contact point by the allowance only.
    lowest = (s.centers_flange[work, 2] + s.radii[work]).max()
    assert np.isclose(lowest, axle[2] + roller.radius_m - roller.contact_allowance_m)
    # It spans the roller's width.
    ends = s.centers_flange[work, 1] + np.array([[-1.0], [1.0]]) * s.radii[work]
    assert ends.min() <= -0.5 * roller.width_m + 1e-12 and ends.max() >= 0.5 * roller.width_m
    # Fork spheres stay clear of a flat surface at the contact.
    assert (s.centers_flange[~work, 2] + s.radii[~work]).max() < axle[2] + roller.radius_m


def test_tool_validation():
    with pytest.raises(LayupError):
        Roller(diameter_m=-0.05)
    with pytest.raises(LayupError):
        Roller(axle_offset_m=0.01)
    with pytest.raises(LayupError):
        Gripper(length_m=0.02)


def test_gripper_tcp_between_fingertips():
    g = Gripper(length_m=0.16)
    assert np.allclose(g.T_flange_tcp[:3, 3], [0.0, 0.0, 0.16])
    s = g.spheres()
    assert not s.contact.any()
    assert np.isclose(g.payload.mass_kg, 1.0)
