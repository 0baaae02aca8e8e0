"""Geometry of the scripted expert: collision points of a body, its narrow side, yaw rotations, overlap tests.

Needs only a MuJoCo model/data pair (or plain arrays): exercised without LIBERO
in the doctests; used by :class:`nowwam.demos.scripted_expert.PickPlaceExpert`.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["body_collision_points", "narrowest_direction", "rect_box_overlaps", "rotation_error", "yaw_rotation"]

_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)


def body_collision_points(model, data, body_id: int) -> np.ndarray:
    """World-frame corners of the collision-geom bounding boxes of a body subtree.

    Args:
        model: ``mujoco.MjModel``.
        data: ``mujoco.MjData`` (after ``mj_forward``).
        body_id: root body of the object.

    Returns:
        ``[8 * n_geoms, 3]`` points; their min / max bound the object.

    Examples:
        A box of half sizes (0.1, 0.02, 0.03) rotated by 90 degrees about z
        (the fields are the ``mujoco.MjModel`` / ``MjData`` ones):

        >>> from types import SimpleNamespace as NS
        >>> m = NS(nbody=2, body_parentid=np.array([0, 0]), ngeom=1, geom_bodyid=np.array([1]),
        ...        geom_contype=np.array([1]), geom_conaffinity=np.array([1]),
        ...        geom_aabb=np.array([[0, 0, 0, 0.1, 0.02, 0.03]]))
        >>> d = NS(geom_xpos=np.array([[0.0, 0, 1]]), geom_xmat=np.array([[0.0, -1, 0, 1, 0, 0, 0, 0, 1]]))
        >>> p = body_collision_points(m, d, 1)
        >>> np.round(p.max(0) - p.min(0), 3).tolist()
        [0.04, 0.2, 0.06]
    """
    bodies = {int(body_id)}
    # a subtree's bodies have larger ids than their parent
    for b in range(int(body_id) + 1, model.nbody):
        if int(model.body_parentid[b]) in bodies:
            bodies.add(b)
    pts = []
    for g in range(model.ngeom):
        if int(model.geom_bodyid[g]) not in bodies:
            continue
        if model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0:
            continue  # visual-only mesh
        center, half = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
        local = center + _SIGNS * half
        pts.append(data.geom_xpos[g] + local @ data.geom_xmat[g].reshape(3, 3).T)
    if not pts:
        raise ValueError(f"body {int(body_id)} has no collision geoms")
    return np.concatenate(pts, 0)


def narrowest_direction(points: np.ndarray, step_deg: float = 5.0) -> tuple[float, float, np.ndarray]:
    """Horizontal direction across which ``points`` are narrowest.

    Args:
        points: ``[N, 3]`` world points.
        step_deg: angular resolution of the search over [0, 180) degrees.

    Returns:
        ``(angle, width, center_xy)``: the direction's angle about world z, the
        extent along it, and the centre of the extents in that rotated frame.

    Examples:
        >>> pts = np.array([[x, y, 0.0] for x in (-0.1, 0.1) for y in (-0.02, 0.02)])
        >>> a, w, c = narrowest_direction(pts)
        >>> round(math.degrees(a)), round(w, 3), np.round(c, 3).tolist()
        (90, 0.04, [0.0, 0.0])
    """
    xy = points[:, :2]
    best = None
    for deg in np.arange(0.0, 180.0, step_deg):
        a = math.radians(deg)
        u = np.array([math.cos(a), math.sin(a)])
        v = np.array([-u[1], u[0]])
        pu, pv = xy @ u, xy @ v
        width = float(pu.max() - pu.min())
        if best is None or width < best[1] - 1e-9:
            center = u * (pu.max() + pu.min()) / 2 + v * (pv.max() + pv.min()) / 2
            best = (a, width, center)
    return best


def yaw_rotation(angle: float) -> np.ndarray:
    """Rotation matrix about world z.

    Examples:
        >>> np.round(yaw_rotation(math.pi / 2) @ np.array([1.0, 0, 0]), 6).tolist()
        [0.0, 1.0, 0.0]
    """
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """World-frame axis-angle ``r`` with ``exp(r) @ current = target``.

    robosuite's OSC applies a delta rotation ``R_goal = exp(delta) @ R_current``
    in the world frame, so this is the rotation part of the command that
    reaches ``target``.

    Examples:
        >>> np.round(rotation_error(yaw_rotation(0.3), np.eye(3)), 6).tolist()
        [0.0, 0.0, 0.3]
    """
    r = target @ current.T
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    angle = math.acos(cos)
    if angle < 1e-9:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    n = np.linalg.norm(axis)
    if n < 1e-9:  # angle ~ pi: axis from the symmetric part
        w, vecs = np.linalg.eigh((r + r.T) / 2)
        axis = vecs[:, np.argmax(w)]
        n = 1.0
    return axis / n * angle


def rect_box_overlaps(rects: np.ndarray, box_corners: np.ndarray, box_axes: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Which oriented rectangles overlap the plane footprint of which 3-D boxes.

    Separating-axis test in the xy plane: the candidate axes are the
    rectangles' edge normals and the normals of the boxes' projected edges
    (the silhouette of a projected box is made of projected box edges).

    Args:
        rects: ``[R, 4, 2]`` rectangle corners, in order around the rectangle.
        box_corners: ``[B, 8, 3]`` world corners of the boxes.
        box_axes: ``[B, 3, 3]`` box edge directions (rows), e.g. the geoms' rotation columns.
        margin: separation below this counts as overlap.

    Returns:
        ``bool [R, B]``.

    Examples:
        >>> sq = np.array([[[0, 0], [1, 0], [1, 1], [0, 1]]], dtype=float)
        >>> rot = yaw_rotation(math.pi / 4)
        >>> diamond = lambda c: ((_SIGNS * 0.5) @ rot.T + np.array([c, c, 0.0]))[None]
        >>> # bounding boxes overlap in both cases; only the first diamond reaches the corner (1, 1)
        >>> rect_box_overlaps(sq, diamond(1.3), rot.T[None]).tolist()
        [[True]]
        >>> rect_box_overlaps(sq, diamond(1.6), rot.T[None]).tolist()
        [[False]]
    """
    bxy = box_corners[..., :2]  # [B, 8, 2]
    edges = rects[:, [1, 3]] - rects[:, [0, 0]]  # [R, 2, 2]
    axes_r = edges / np.maximum(np.linalg.norm(edges, axis=-1, keepdims=True), 1e-12)
    pr = np.einsum("rkd,rad->rak", rects, axes_r)  # [R, 2, 4]
    pb = np.einsum("bkd,rad->rbak", bxy, axes_r)  # [R, B, 2, 8]
    sep = ((pr.max(-1)[:, None] + margin < pb.min(-1)) | (pr.min(-1)[:, None] - margin > pb.max(-1))).any(-1)
    normals = np.stack([-box_axes[..., 1], box_axes[..., 0]], -1)  # [B, 3, 2]
    norm = np.linalg.norm(normals, axis=-1, keepdims=True)
    valid = norm[..., 0] > 1e-6  # vertical edges project to points
    normals = normals / np.maximum(norm, 1e-12)
    qb = np.einsum("bkd,bad->bak", bxy, normals)  # [B, 3, 8]
    qr = np.einsum("rkd,bad->rbak", rects, normals)  # [R, B, 3, 4]
    sep_b = (qr.max(-1) + margin < qb.min(-1)[None]) | (qr.min(-1) - margin > qb.max(-1)[None])
    sep |= (sep_b & valid[None]).any(-1)
    return ~sep


def _wrap_half_pi(a: float) -> float:
    # the parallel gripper is symmetric under a half turn
    return (a + math.pi / 2) % math.pi - math.pi / 2
