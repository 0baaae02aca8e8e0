"""Geometry and goal parsing of the scripted LIBERO expert (no simulator needed)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from nowwam.demos.scripted_expert import (
    PickPlaceGoal,
    UnsupportedTaskError,
    body_collision_points,
    narrowest_direction,
    parse_pick_place_goal,
    rotation_error,
    yaw_rotation,
)


def test_parse_goal_in_and_on():
    assert parse_pick_place_goal([["in", "alphabet_soup_1", "basket_1_contain_region"]]) == PickPlaceGoal(
        "in", "alphabet_soup_1", "basket_1_contain_region"
    )
    assert parse_pick_place_goal((("On", "akita_black_bowl_1", "plate_1"),)).relation == "on"


@pytest.mark.parametrize(
    "goal",
    [[], [["open", "drawer_1"]], [["on", "a", "b"], ["on", "c", "d"]], [["turnon", "stove_1"]]],
)
def test_parse_goal_rejects_non_pick_place(goal):
    with pytest.raises(UnsupportedTaskError, match="pick-and-place"):
        parse_pick_place_goal(goal)


def test_narrowest_direction_rotated_box():
    # a 0.2 x 0.04 footprint rotated by 30 degrees: narrow side at 120 degrees
    base = np.array([[x, y, 0.0] for x in (-0.1, 0.1) for y in (-0.02, 0.02)])
    pts = base @ yaw_rotation(math.radians(30)).T + np.array([0.3, -0.1, 0.0])
    angle, width, center = narrowest_direction(pts, step_deg=1.0)
    assert math.degrees(angle) == pytest.approx(120.0, abs=1.0)
    assert width == pytest.approx(0.04, abs=2e-3)
    np.testing.assert_allclose(center, [0.3, -0.1], atol=2e-3)


def test_rotation_error_reaches_target():
    rng = np.random.default_rng(0)
    for _ in range(20):
        # random rotations from random axis-angles, including near-pi ones
        def rot(v):
            a = np.linalg.norm(v)
            k = v / a
            kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
            return np.eye(3) + math.sin(a) * kx + (1 - math.cos(a)) * kx @ kx

        cur = rot(rng.normal(size=3))
        tgt = rot(rng.normal(size=3))
        err = rotation_error(tgt, cur)
        assert np.linalg.norm(err) <= math.pi + 1e-9
        np.testing.assert_allclose(rot(err) @ cur, tgt, atol=1e-6)
    np.testing.assert_array_equal(rotation_error(np.eye(3), np.eye(3)), np.zeros(3))


def test_body_collision_points_real_mujoco():
    mujoco = pytest.importorskip("mujoco")
    xml = """
    <mujoco><worldbody>
      <body name="obj" pos="0.1 0.2 0.5" euler="0 0 90">
        <geom type="box" size="0.05 0.01 0.02"/>
        <geom type="sphere" size="0.5" contype="0" conaffinity="0"/>
        <body name="child" pos="0 0 0.05"><geom type="box" size="0.01 0.01 0.01"/></body>
      </body>
      <body name="other" pos="1 1 1"><geom type="box" size="0.3 0.3 0.3"/></body>
    </worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    pts = body_collision_points(m, d, m.body("obj").id)
    # the visual-only sphere and the other body are excluded, the child included
    np.testing.assert_allclose(pts.min(0), [0.09, 0.15, 0.48], atol=1e-6)
    np.testing.assert_allclose(pts.max(0), [0.11, 0.25, 0.56], atol=1e-6)


def test_rect_box_overlaps_matches_sampling():
    from nowwam.demos.scripted_expert import _SIGNS, rect_box_overlaps

    rng = np.random.default_rng(1)
    grid = np.stack(np.meshgrid(np.linspace(-1, 1, 13), np.linspace(-1, 1, 13)), -1).reshape(-1, 2)
    checked = {True: 0, False: 0}
    for _ in range(200):
        ra, ba = rng.uniform(0, np.pi, 2)
        rh, bh = rng.uniform(0.05, 0.3, 2), rng.uniform(0.05, 0.3, 3)
        rc, bc = rng.uniform(-0.4, 0.4, 2), rng.uniform(-0.4, 0.4, 2)
        r2 = yaw_rotation(ra)[:2, :2]
        rect = (np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * rh) @ r2.T + rc
        b3 = yaw_rotation(ba)
        box = (_SIGNS * bh) @ b3.T + np.array([*bc, 0.0])
        got = bool(rect_box_overlaps(rect[None], box[None], b3.T[None])[0, 0])
        pr = (grid * rh) @ r2.T + rc
        pb = (grid * bh[:2]) @ b3[:2, :2].T + bc
        dist = np.min(np.linalg.norm(pr[:, None] - pb[None], axis=-1))
        if dist < 1e-9 or np.any(np.all(np.abs((pr - bc) @ b3[:2, :2]) <= bh[:2], -1)):
            assert got, (rect, box)
            checked[True] += 1
        elif dist > 0.03:
            assert not got, (rect, box, dist)
            checked[False] += 1
    assert min(checked.values()) > 20
