"""A scripted pick-and-place expert for LIBERO, driven by privileged simulator state.

The expert reads the task's BDDL goal (``("in", X, Y)`` or ``("on", X, Y)``),
the object poses and collision geometry from ``env.sim``, and plays a waypoint
state machine::

    approach (above X, gripper yawed to X's narrow side) -> descend -> close ->
    lift -> transport (above Y) -> lower -> release -> retreat

Every action is LIBERO's 7-dim ``OSC_POSE`` delta command in [-1, 1]: a
clipped P-controller on the end-effector position (3), a P-controller that
holds a fixed top-down orientation (3; zero apart from the yaw needed for the
grasp and small drift corrections), and the gripper (-1 open, +1 close).

Objects too wide for the gripper (bowls) are grasped by the rim; everything
else across its narrowest horizontal extent. A grasp that did not lift the
object is retried.

The geometry helpers (:mod:`nowwam.demos.geometry`) need only a MuJoCo
model/data pair and are exercised without LIBERO in the doctests;
:class:`PickPlaceExpert` needs a LIBERO ``ControlEnv`` (``OffScreenRenderEnv``).
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

# the geometry lives apart; its public names stay importable from here (the expert's API since it was one file)
from nowwam.demos.geometry import (
    _SIGNS,
    _wrap_half_pi,
    body_collision_points,
    narrowest_direction,
    rect_box_overlaps,
    rotation_error,
    yaw_rotation,
)

__all__ = [
    "ExpertConfig",
    "expert_fingerprint",
    "Phase",
    "PickPlaceGoal",
    "PickPlaceExpert",
    "UnsupportedTaskError",
    "parse_pick_place_goal",
    "body_collision_points",
    "narrowest_direction",
    "yaw_rotation",
    "rotation_error",
    "rect_box_overlaps",
]


class UnsupportedTaskError(ValueError):
    """The task's BDDL goal is not a single pick-and-place predicate."""


@dataclass(frozen=True)
class PickPlaceGoal:
    """What to pick and where to put it.

    Attributes:
        relation: ``"in"`` or ``"on"``.
        obj: name of the object to move (a key of ``env.objects_dict``).
        target: goal argument: an object / fixture name or a region site name.
    """

    relation: str
    obj: str
    target: str


def parse_pick_place_goal(goal_state) -> PickPlaceGoal:
    """Turn a parsed BDDL goal into a :class:`PickPlaceGoal`.

    Args:
        goal_state: ``env.parsed_problem["goal_state"]``, a list of predicates
            such as ``[["in", "alphabet_soup_1", "basket_1_contain_region"]]``.

    Raises:
        UnsupportedTaskError: the goal is not exactly one ``in`` / ``on`` predicate.

    Examples:
        >>> parse_pick_place_goal([["On", "akita_black_bowl_1", "plate_1"]])
        PickPlaceGoal(relation='on', obj='akita_black_bowl_1', target='plate_1')
        >>> parse_pick_place_goal([["open", "drawer_1"]])
        Traceback (most recent call last):
        ...
        nowwam.demos.scripted_expert.UnsupportedTaskError: goal [['open', 'drawer_1']] is not a single ('in'|'on', object, target) predicate; the scripted expert only solves pick-and-place tasks
    """
    preds = [list(p) for p in goal_state]
    if len(preds) != 1 or len(preds[0]) != 3 or str(preds[0][0]).lower() not in ("in", "on"):
        raise UnsupportedTaskError(
            f"goal {preds} is not a single ('in'|'on', object, target) predicate; "
            "the scripted expert only solves pick-and-place tasks"
        )
    rel, obj, target = preds[0]
    return PickPlaceGoal(str(rel).lower(), str(obj), str(target))


# --------------------------------------------------------------------------------------
# expert
# --------------------------------------------------------------------------------------
class Phase(enum.Enum):
    """Waypoint phases of :class:`PickPlaceExpert`."""

    APPROACH = "approach"
    DESCEND = "descend"
    CLOSE = "close"
    LIFT = "lift"
    TRANSPORT = "transport"
    LOWER = "lower"
    RELEASE = "release"
    RETREAT = "retreat"
    DONE = "done"
    FAILED = "failed"


@dataclass
class ExpertConfig:
    """Gains, clearances and timeouts of :class:`PickPlaceExpert` (metres, steps).

    Attributes:
        pos_gain: action per metre of position error (action 1 = 5 cm OSC goal offset).
        rot_gain: action per radian of orientation error (action 1 = 0.5 rad).
        max_pos_action: clip of the position command (slower, smoother motion below 1).
        min_pos_action: floor of the position command's size while a waypoint is still
            ``pos_tol``-far or more (0: a pure proportional approach, which slows toward
            every waypoint without end). The floor makes the expert *arrive*: a policy that
            imitates an asymptotic approach stalls just short of the grasp point and never
            sees the pose where the gripper closes (``benchmarks/diagnose_rollouts.py``).
        max_rot_action: clip of the rotation command.
        hover: height of the approach waypoint above the grasp point.
        carry_clearance: clearance of the held object above every other object while carrying.
        release_clearance: gap between the held object's bottom and the target's top at release.
        gripper_open_width: objects narrower than this are grasped across; wider ones by the rim.
        grasp_depth: how far below an object's top the fingers close (capped by its height).
        rim_inset: distance inside the rim's outer edge for rim grasps.
        close_steps / release_steps: gripper actuation time (``close_steps`` at most: the
            lift starts as soon as the fingers have stopped closing, after ``min_close_steps``,
            so that no stretch of identical observations ends on a timer only the expert sees).
        min_close_steps: gripper steps before the fingers' stillness ends the close.
        close_still_width: finger-width change per step (m) below which the fingers are still.
        phase_timeout: steps before a moving phase gives up on its waypoint and moves on.
        max_grasp_attempts: re-grasps after a failed lift.
        pos_tol: waypoint reached when the position error is below this.
        noise: std of Gaussian noise added to the position command (diversity; 0 = deterministic).
    """

    pos_gain: float = 10.0
    rot_gain: float = 2.0
    max_pos_action: float = 1.0
    min_pos_action: float = 0.25
    max_rot_action: float = 0.5
    hover: float = 0.08
    carry_clearance: float = 0.05
    release_clearance: float = 0.02
    gripper_open_width: float = 0.07
    grasp_depth: float = 0.03
    rim_inset: float = 0.012
    close_steps: int = 12
    min_close_steps: int = 4
    close_still_width: float = 2e-4
    release_steps: int = 10
    retreat_height: float = 0.08
    phase_timeout: int = 80
    max_grasp_attempts: int = 3
    pos_tol: float = 0.01
    noise: float = 0.0
    seed: int | None = None


def expert_fingerprint(config: ExpertConfig | None = None) -> str:
    """Six hex digits naming the expert's settings, for demonstration caches.

    A cache of demonstrations recorded with other gains (or an older default) has
    another name, so changing the expert never reuses its stale demonstrations.

    Examples:
        >>> expert_fingerprint() == expert_fingerprint(ExpertConfig())
        True
        >>> expert_fingerprint() != expert_fingerprint(ExpertConfig(min_pos_action=0.0))
        True
    """
    import hashlib
    import json
    from dataclasses import asdict

    fields = asdict(config or ExpertConfig())
    return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:6]


class PickPlaceExpert:
    """Waypoint expert for one LIBERO pick-and-place task.

    Args:
        env: a LIBERO ``ControlEnv`` / ``OffScreenRenderEnv`` (``env.env`` is
            the robosuite task with ``parsed_problem``, ``objects_dict``,
            ``obj_body_id`` and ``object_sites_dict``).
        config: gains and clearances.

    Call :meth:`reset` after the init state is set (and the scene has
    settled), then :meth:`act` with each new observation dict.

    Examples:
        >>> expert = PickPlaceExpert(env)  # doctest: +SKIP
        >>> expert.reset(obs)  # doctest: +SKIP
        >>> action = expert.act(obs)  # doctest: +SKIP
    """

    def __init__(self, env, config: ExpertConfig | None = None):
        self.env = env
        self.task = env.env
        self.cfg = config or ExpertConfig()
        self.goal = parse_pick_place_goal(self.task.parsed_problem["goal_state"])
        if self.goal.obj not in self.task.objects_dict:
            raise UnsupportedTaskError(f"goal object {self.goal.obj!r} is not a movable object of the task")
        self._rng = np.random.default_rng(self.cfg.seed)
        self.phase = Phase.APPROACH
        self.log: list[str] = []

    # -- simulator reads -----------------------------------------------------------
    @property
    def _m(self):
        return self.task.sim.model._model

    @property
    def _d(self):
        return self.task.sim.data._data

    def _body_id(self, name: str) -> int:
        if name in self.task.obj_body_id:
            return int(self.task.obj_body_id[name])
        return int(self._m.body(name).id)

    def _points(self, name: str) -> np.ndarray:
        return body_collision_points(self._m, self._d, self._body_id(name))

    def _eef(self) -> tuple[np.ndarray, np.ndarray]:
        site = self._d.site("gripper0_grip_site")
        return site.xpos.copy(), site.xmat.reshape(3, 3).copy()

    def _finger_angle(self) -> float:
        axis = self._d.body("gripper0_leftfinger").xpos - self._d.body("gripper0_rightfinger").xpos
        return math.atan2(axis[1], axis[0])

    def _gripper_width(self) -> float:
        q = self.task.sim.data.get_joint_qpos
        return float(q("gripper0_finger_joint1") - q("gripper0_finger_joint2"))

    def _target_geometry(self) -> tuple[np.ndarray, float]:
        """Goal xy (for the moved object's centre) and the height to clear above it."""
        name = self.goal.target
        sites = getattr(self.task, "object_sites_dict", {})
        if name in sites:
            xy = self._d.site(name).xpos[:2].copy()
            parent = getattr(sites[name], "parent_name", None)
            body = parent if parent in self.task.obj_body_id else None
            if body is None:
                # region on a fixture or the table: the site's own height
                top = float(self._d.site(name).xpos[2])
            else:
                top = float(self._points(body)[:, 2].max())
            return xy, top
        pts = self._points(name)
        xy = self._d.body(self._body_id(name)).xpos[:2].copy()
        return xy, float(pts[:, 2].max())

    def _obstacle_top(self) -> float:
        tops = [self._points(n)[:, 2].max() for n in self.task.objects_dict if n != self.goal.obj]
        return float(max(tops)) if tops else float(self._points(self.goal.obj)[:, 2].min())

    # -- planning ---------------------------------------------------------------------
    def _gripper_parts(self) -> np.ndarray:
        """Collision geoms of the open gripper as ``[P, 5]`` (xmin, xmax, ymin, ymax, zmin).

        In a frame centred on the grip site, x along the finger axis, z up.
        """
        m, d = self._m, self._d
        root = int(m.body("gripper0_right_gripper").id)
        site = self._d.site("gripper0_grip_site").xpos
        rot = yaw_rotation(-self._finger_angle())
        parts = []
        for g in range(m.ngeom):
            b = int(m.geom_bodyid[g])
            while b not in (0, root):
                b = int(m.body_parentid[b])
            if b != root or (m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0):
                continue
            local = (d.geom_xpos[g] + (m.geom_aabb[g, :3] + _SIGNS * m.geom_aabb[g, 3:]) @ d.geom_xmat[g].reshape(3, 3).T - site) @ rot.T
            parts.append([local[:, 0].min(), local[:, 0].max(), local[:, 1].min(), local[:, 1].max(), local[:, 2].min()])
        return np.asarray(parts)

    def _obstacles(self, near_xy: np.ndarray, radius: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
        """Oriented boxes ``(corners [B, 8, 3], axes [B, 3, 3])`` of collision geoms the gripper could hit.

        Every geom except the robot's, the floor's (world body) and the moved object's.
        """
        m, d = self._m, self._d
        skip = set()
        obj_root = self._body_id(self.goal.obj)
        for b in range(m.nbody):
            name = m.body(b).name
            r = b
            while r not in (0, obj_root):
                r = int(m.body_parentid[r])
            if b == 0 or r == obj_root or name.startswith(("robot0_", "gripper0_", "mount0_")):
                skip.add(b)
        corners, axes = [], []
        for g in range(m.ngeom):
            if int(m.geom_bodyid[g]) in skip or (m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0):
                continue
            rot = d.geom_xmat[g].reshape(3, 3)
            c = d.geom_xpos[g] + (m.geom_aabb[g, :3] + _SIGNS * m.geom_aabb[g, 3:]) @ rot.T
            if np.all(np.abs(np.clip(near_xy, c[:, :2].min(0), c[:, :2].max(0)) - near_xy) < radius):
                corners.append(c)
                axes.append(rot.T)
        if not corners:
            return np.zeros((0, 8, 3)), np.zeros((0, 3, 3))
        return np.asarray(corners), np.asarray(axes)

    def _collisions(self, xy: np.ndarray, z: float, finger_angle: float, parts, obstacles) -> int:
        """Gripper geoms that would hit an obstacle on the way down to ``(xy, z)``."""
        corners_b, axes_b = obstacles
        if len(corners_b) == 0:
            return 0
        rot = yaw_rotation(finger_angle)[:2, :2]
        corners = np.stack([parts[:, [0, 2]], parts[:, [1, 2]], parts[:, [1, 3]], parts[:, [0, 3]]], 1)  # [P, 4, 2]
        rects = corners @ rot.T + xy
        hit = rect_box_overlaps(rects, corners_b, axes_b, margin=0.004)
        # an obstacle is in the way if it rises above the part's lowest point
        hit &= corners_b[None, :, :, 2].max(-1) > (z + parts[:, 4])[:, None] + 0.002
        return int(hit.any(1).sum())

    def _plan_grasp(self) -> None:
        cfg = self.cfg
        pts = self._points(self.goal.obj)
        top, bottom = float(pts[:, 2].max()), float(pts[:, 2].min())
        angle, width, center = narrowest_direction(pts)
        finger = self._finger_angle()
        parts = self._parts
        obstacles = self._obstacles(center)
        cands = []  # (collisions, tie-break, xy, yaw, z)
        if width <= cfg.gripper_open_width:
            self.grasp_kind = "across"
            z = max(top - min(cfg.grasp_depth, (top - bottom) / 2), bottom + 0.015)
            for ddeg in (0, -10, 10, -20, 20):
                a = angle + math.radians(ddeg)
                u = np.array([math.cos(a), math.sin(a)])
                v = np.array([-u[1], u[0]])
                if ddeg and float(np.ptp(pts[:, :2] @ u)) > cfg.gripper_open_width - 0.005:
                    continue
                pv = pts[:, :2] @ v
                c_v = (pv.max() + pv.min()) / 2
                half = max((pv.max() - pv.min()) / 2 - 0.015, 0.0)
                for off in np.linspace(-half, half, 7) if half > 0.004 else [0.0]:
                    xy = center + v * (off + c_v - center @ v)
                    yaw = _wrap_half_pi(a - finger)
                    n = self._collisions(xy, z, finger + yaw, parts, obstacles)
                    cands.append((n, abs(off) + 0.001 * abs(ddeg), xy, yaw, z))
        else:
            # rim grasp: the fingers straddle the wall, closing radially
            self.grasp_kind = "rim"
            z = top - min(0.02, (top - bottom) / 2)
            # a deeper inset pulls the outer finger in (tight spots, e.g. a drawer)
            for k, inset in enumerate((cfg.rim_inset, cfg.rim_inset + 0.01, cfg.rim_inset + 0.02)):
                for deg in range(0, 360, 15):
                    a = math.radians(deg)
                    u = np.array([math.cos(a), math.sin(a)])
                    pu = pts[:, :2] @ u
                    radius = (pu.max() - pu.min()) / 2
                    c_u = (pu.max() + pu.min()) / 2
                    xy = center + u * (c_u - center @ u + radius - inset)
                    yaw = _wrap_half_pi(a - finger)
                    n = self._collisions(xy, z, finger + yaw, parts, obstacles)
                    cands.append((n, k + abs(yaw) / math.pi, xy, yaw, z))
        n, _, xy, yaw, z = min(cands, key=lambda c: (c[0], c[1]))
        self.grasp_xy = np.asarray(xy, dtype=np.float64)
        self.grasp_z = float(z)
        self.obj_z0 = float(self._d.body(self._body_id(self.goal.obj)).xpos[2])
        self.grasp_rot = yaw_rotation(yaw) @ self.rot0
        self.log.append(f"grasp {self.grasp_kind} width={width:.3f} yaw={math.degrees(yaw):.0f} z={z:.3f} collisions={n}")

    def reset(self, obs: dict | None = None) -> None:
        """Plan a new episode from the current simulator state."""
        pos, rot = self._eef()
        self.rot0 = rot
        self._parts = self._gripper_parts()
        self.attempts = 0
        self.log = []
        self._plan_grasp()
        self.carry_z = None
        self._enter(Phase.APPROACH)

    def _enter(self, phase: Phase) -> None:
        self.phase = phase
        self._t = 0
        self._stall = 0
        self._last_pos = None
        self._last_width: float | None = None  # the CLOSE phase's previous finger width
        self.log.append(phase.value)

    # -- control -----------------------------------------------------------------------
    def _command(self, target_pos: np.ndarray, target_rot: np.ndarray, gripper: float, max_pos: float | None = None) -> np.ndarray:
        pos, rot = self._eef()
        err = target_pos - pos
        dp = np.clip(self.cfg.pos_gain * err, -1.0, 1.0)
        lim = self.cfg.max_pos_action if max_pos is None else max_pos
        dp = np.clip(dp, -lim, lim)
        size, dist = float(np.linalg.norm(dp)), float(np.linalg.norm(err))
        floor = min(self.cfg.min_pos_action, lim)
        if 0.0 < size < floor and dist >= self.cfg.pos_tol:  # keep moving until the waypoint is reached
            dp = dp * (floor / size)
        if self.cfg.noise > 0:
            dp = np.clip(dp + self._rng.normal(0.0, self.cfg.noise, 3), -1.0, 1.0)
        dr = np.clip(self.cfg.rot_gain * rotation_error(target_rot, rot), -self.cfg.max_rot_action, self.cfg.max_rot_action)
        return np.concatenate([dp, dr, [gripper]]).astype(np.float64)

    def _reached(self, target: np.ndarray, tol: float | None = None) -> bool:
        pos, _ = self._eef()
        err = float(np.linalg.norm(target - pos))
        # stalled: blocked by contact or converging very slowly
        if self._last_pos is not None and np.linalg.norm(pos - self._last_pos) < 5e-4:
            self._stall += 1
        else:
            self._stall = 0
        self._last_pos = pos
        return err < (tol or self.cfg.pos_tol) or self._stall > 8 or self._t > self.cfg.phase_timeout

    def act(self, obs: dict | None = None) -> np.ndarray:
        """The next 7-dim action (delta pos 3, delta axis-angle 3, gripper)."""
        self._t += 1
        cfg = self.cfg
        ph = self.phase
        obj_pos = self._d.body(self._body_id(self.goal.obj)).xpos.copy()
        if ph is Phase.APPROACH:
            hover_z = max(self.grasp_z + cfg.hover, float(self._points(self.goal.obj)[:, 2].max()) + 0.04)
            tgt = np.array([*self.grasp_xy, hover_z])
            a = self._command(tgt, self.grasp_rot, -1.0)
            rot_ok = np.linalg.norm(rotation_error(self.grasp_rot, self._eef()[1])) < 0.05
            if self._reached(tgt, 0.015) and (rot_ok or self._t > cfg.phase_timeout):
                self._enter(Phase.DESCEND)
            return a
        if ph is Phase.DESCEND:
            tgt = np.array([*self.grasp_xy, self.grasp_z])
            a = self._command(tgt, self.grasp_rot, -1.0, max_pos=0.5)
            if self._reached(tgt, 0.006):
                self._enter(Phase.CLOSE)
            return a
        if ph is Phase.CLOSE:
            tgt = np.array([*self.grasp_xy, self.grasp_z])
            a = self._command(tgt, self.grasp_rot, 1.0)
            width = self._gripper_width()
            still = self._last_width is not None and abs(width - self._last_width) < cfg.close_still_width
            settled = self._t >= cfg.min_close_steps and still
            self._last_width = width
            if self._t >= cfg.close_steps or settled:
                pos = self._eef()[0]
                self.hold_offset = obj_pos[:2] - pos[:2]
                self.hold_bottom = pos[2] - float(self._points(self.goal.obj)[:, 2].min())
                clear = max(self._obstacle_top(), self._target_geometry()[1]) + cfg.carry_clearance
                self.carry_z = max(clear + self.hold_bottom, pos[2] + 0.10)
                self._enter(Phase.LIFT)
            return a
        if ph is Phase.LIFT:
            pos = self._eef()[0]
            tgt = np.array([pos[0], pos[1], self.carry_z])
            tgt[:2] = self.grasp_xy
            a = self._command(tgt, self.grasp_rot, 1.0)
            lifted = pos[2] - self.grasp_z
            if lifted > 0.05 and obj_pos[2] - self.obj_z0 < 0.5 * lifted - 0.01 or self._gripper_width() < 0.002:
                # the object stayed behind (or the fingers closed on nothing): re-grasp
                self.attempts += 1
                self.log.append(f"grasp failed (attempt {self.attempts})")
                if self.attempts >= cfg.max_grasp_attempts:
                    self._enter(Phase.FAILED)
                else:
                    self._plan_grasp()
                    self._enter(Phase.APPROACH)
                return np.array([0, 0, 0, 0, 0, 0, -1.0])
            if self._reached(tgt, 0.02):
                self.hold_offset = obj_pos[:2] - pos[:2]
                self._enter(Phase.TRANSPORT)
            return a
        if ph is Phase.TRANSPORT:
            goal_xy, _ = self._target_geometry()
            tgt = np.array([*(goal_xy - self.hold_offset), self.carry_z])
            a = self._command(tgt, self.grasp_rot, 1.0)
            if self._reached(tgt, 0.01):
                self._enter(Phase.LOWER)
            return a
        if ph is Phase.LOWER:
            goal_xy, top = self._target_geometry()
            z = top + self.hold_bottom + cfg.release_clearance
            tgt = np.array([*(goal_xy - self.hold_offset), z])
            a = self._command(tgt, self.grasp_rot, 1.0, max_pos=0.5)
            if self._reached(tgt, 0.008):
                self._enter(Phase.RELEASE)
            return a
        if ph is Phase.RELEASE:
            pos = self._eef()[0]
            a = self._command(pos, self.grasp_rot, -1.0)
            a[:3] = 0.0
            if self._t >= cfg.release_steps:
                self.retreat_pos = pos + np.array([0.0, 0.0, cfg.retreat_height])
                self._enter(Phase.RETREAT)
            return a
        if ph is Phase.RETREAT:
            a = self._command(self.retreat_pos, self.grasp_rot, -1.0)
            if self._reached(self.retreat_pos, 0.01):
                self._enter(Phase.DONE)
            return a
        # DONE / FAILED: hold still, gripper open
        return np.array([0, 0, 0, 0, 0, 0, -1.0])
