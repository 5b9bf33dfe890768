"""Grasp geometry: tip targets mapped back through each finger's base transform land on the contact
points (computed here from the shape by hand), bases face the object, targets are within reach."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cangrip.hil_sim.geometry import Box, Disc, GraspError, knuckle_configuration, make_grasp

L = 0.04


def local_to_world(base: tuple[float, float], heading: float, p_local: np.ndarray) -> np.ndarray:
    """The finger frame as the paper defines it: +y axis at heading h from world +y towards +x,
    +x axis 90 degrees clockwise of it."""
    y_axis = np.array([math.sin(heading), math.cos(heading)])
    x_axis = np.array([math.cos(heading), -math.sin(heading)])
    return np.asarray(base) + p_local[0] * x_axis + p_local[1] * y_axis


def fk_tip(q: np.ndarray) -> np.ndarray:
    a = np.cumsum(q)
    return np.array([L * np.sin(a).sum(), L * np.cos(a).sum()])


@pytest.mark.parametrize("n", [1, 2, 3, 5, 8])
def test_disc_tip_targets_map_back_to_contact_points(n: int) -> None:
    r = 0.025
    grasp = make_grasp(n, Disc(r), pose0=(0.0, 0.0, 0.0))
    rng = np.random.default_rng(n)
    for _ in range(20):
        x, y, th = rng.uniform(-0.015, 0.015), rng.uniform(-0.015, 0.015), rng.uniform(-0.5, 0.5)
        targets = grasp.tip_targets((x, y, th))
        for i, (b, t) in enumerate(zip(grasp.bases, targets, strict=True)):
            ang = math.pi + 2 * math.pi * i / n + th  # the contact rotates with the object
            contact = np.array([x, y]) + r * np.array([math.cos(ang), math.sin(ang)])
            np.testing.assert_allclose(local_to_world(b.position_m, b.heading_rad, t), contact, atol=1e-12)
            assert np.hypot(*t) < 3 * L  # within reach


def test_disc_bases_on_circle_facing_the_centre_with_nominal_target_at_half_reach() -> None:
    grasp = make_grasp(3, Disc(0.025), pose0=(0.01, -0.02, 0.3))
    for b in grasp.bases:
        d = np.array([0.01, -0.02]) - np.asarray(b.position_m)
        assert np.hypot(*d) == pytest.approx(0.085, abs=1e-12)
        y_axis = np.array([math.sin(b.heading_rad), math.cos(b.heading_rad)])
        assert y_axis @ d / np.hypot(*d) == pytest.approx(1.0, abs=1e-12)  # +y points at the object
    np.testing.assert_allclose(grasp.tip_targets((0.01, -0.02, 0.3)), [[0.0, 0.06]] * 3, atol=1e-12)


def test_box_contacts_on_faces_with_face_normals() -> None:
    box = Box(0.03, 0.02)
    grasp = make_grasp(4, box, first_angle_rad=0.3)
    for c in grasp.contacts:
        px, py = c.point_m
        on_x_face = abs(abs(px) - 0.03) < 1e-12 and abs(py) <= 0.02 + 1e-12
        on_y_face = abs(abs(py) - 0.02) < 1e-12 and abs(px) <= 0.03 + 1e-12
        assert on_x_face or on_y_face
        expected = (-math.copysign(1, px), 0.0) if on_x_face else (0.0, -math.copysign(1, py))
        np.testing.assert_allclose(c.normal, expected, atol=1e-12)
    for th in (0.0, 0.4):
        pose = (0.005, 0.0, th)
        rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
        for b, c, t in zip(grasp.bases, grasp.contacts, grasp.tip_targets(pose), strict=True):
            contact = np.array(pose[:2]) + rot @ np.asarray(c.point_m)
            np.testing.assert_allclose(local_to_world(b.position_m, b.heading_rad, t), contact, atol=1e-12)


def test_nominal_target_is_reached_by_a_finger_configuration() -> None:
    """A finger configuration touches the nominal target (0, 0.06) with its last link along +y (so it meets
    the object end-on): t1 + t2 + t3 = 0 puts M2 at target - (0, l), which the first two links reach when
    |M2| <= 2l; the two-link closed form gives the configuration, checked by FK (no grid search)."""
    target = np.asarray(make_grasp(3).tip_targets((0.0, 0.0, 0.0))[0])
    m2 = target - np.array([0.0, L])
    d = float(np.hypot(*m2))
    assert d <= 2 * L
    t2 = math.acos((d * d - 2 * L * L) / (2 * L * L))
    t1 = math.atan2(m2[0], m2[1]) - t2 / 2
    q = np.array([t1, t2, -t1 - t2])
    np.testing.assert_allclose(fk_tip(q), target, atol=1e-15)


def test_knuckle_configuration_reaches_every_nominal_target() -> None:
    for n, shape in ((3, Disc()), (4, Box(0.03, 0.02)), (8, Disc())):
        grasp = make_grasp(n, shape, first_angle_rad=0.2)
        for pose in ((0.0, 0.0, 0.0), (0.01, -0.005, 0.3)):
            for t in grasp.tip_targets(pose):
                q = knuckle_configuration(t)
                np.testing.assert_allclose(fk_tip(np.array(q)), t, atol=1e-14)
                # the last link points along the target direction
                heading_3 = q[0] + q[1] + q[2]
                assert math.atan2(t[0], t[1]) == pytest.approx(heading_3, abs=1e-12)
    with pytest.raises(GraspError, match="knuckle_configuration"):
        knuckle_configuration((0.0, 0.13))


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"n_fingers": 0}, "n_fingers"),
    ({"n_fingers": 9}, "n_fingers"),
    ({"standoff_m": 0.2}, "beyond"),
    ({"standoff_m": -0.01}, "standoff_m"),
    ({"pose0": (0.0, math.nan, 0.0)}, "pose0"),
])
def test_bad_grasp_arguments_say_what(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(GraspError, match=match):
        make_grasp(**kwargs)  # type: ignore[arg-type]


def test_bad_shapes_and_poses_say_what() -> None:
    with pytest.raises(GraspError, match="radius_m"):
        Disc(0.0)
    with pytest.raises(GraspError, match="half_height_m"):
        Box(0.02, -1.0)
    with pytest.raises(GraspError, match="pose"):
        make_grasp(3).tip_targets((0.0, 0.0))
