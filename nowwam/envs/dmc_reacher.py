"""dm_control's ``reacher-easy`` from pixels as a TorchRL env, and a scripted expert for it.

The two-link planar reacher must bring its fingertip onto a randomly placed
target. :func:`make_reacher_env` returns it through TorchRL's
:class:`~torchrl.envs.DMControlWrapper` with small rendered frames under
``"pixels"`` (``uint8 [H, W, 3]``) and the proprioception (joint angles and
velocities) concatenated under ``("observation", "state")``. The target
position is only visible in the pixels; its privileged offset ``"to_target"``
stays in the tensordict for the expert, so a policy that is meant to act from
pixels must simply not read it.

:class:`ReacherExpert` solves the task from that privileged state: a damped
least-squares inverse-kinematics step towards the target turned into joint
torques, with velocity damping.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import CatTensors, Compose, DoubleToFloat, TransformedEnv

from nowwam.envs._mujoco_gl import ensure_headless_gl
from nowwam.keys import ACTION_KEY, STATE_KEY

__all__ = ["REACHER_LINKS", "ReacherExpert", "make_reacher_env", "simplify_rendering"]

#: Shoulder-to-wrist and wrist-to-fingertip lengths of dm_control's reacher (metres).
REACHER_LINKS: tuple[float, float] = (0.12, 0.12)


def simplify_rendering(physics) -> None:
    """Turn off shadows, floor reflections and multisampling of a dm_control ``Physics``.

    With a software OpenGL (Mesa's EGL / OSMesa on a CPU machine) these effects
    are most of the cost of a small frame; the scene keeps every object, its
    colour and the floor grid. Call it before the physics first renders
    (multisampling is fixed when the offscreen buffer is created).
    """
    physics.model.light_castshadow[:] = 0
    physics.model.mat_reflectance[:] = 0
    physics.model.vis.quality.offsamples = 0


def _pixel_wrapper(dm_env, size: int, camera_id: int):
    """dm_control's pixel wrapper, rendering through one long-lived camera.

    ``pixels.Wrapper`` calls ``physics.render`` per step, which builds a new
    ``Camera`` (and its ``mjvScene``) every time; keeping one camera makes a
    64x64 frame several times cheaper on a CPU. The frames are identical.
    """
    from dm_control.mujoco import Camera
    from dm_control.suite.wrappers import pixels

    class CachedCameraPixels(pixels.Wrapper):
        def __init__(self, env) -> None:
            super().__init__(env, pixels_only=False,
                             render_kwargs={"height": size, "width": size, "camera_id": camera_id})
            self._camera = Camera(env.physics, height=size, width=size, camera_id=camera_id)

        def _add_pixel_observation(self, time_step):
            observation = type(time_step.observation)(time_step.observation)
            observation[self._observation_key] = self._camera.render()
            return time_step._replace(observation=observation)

    return CachedCameraPixels(dm_env)


def make_reacher_env(
    seed: int = 0,
    *,
    image_size: int = 64,
    time_limit: float = 1.5,
    cheap_render: bool = True,
    camera_id: int = 0,
) -> TransformedEnv:
    """Build dm_control's ``reacher-easy`` rendering ``image_size``-square frames.

    TorchRL's :class:`~torchrl.envs.DMControlEnv` forwards its keyword
    arguments to the dm_control task and renders 240x320 frames, so the suite
    environment is built here, given a pixel wrapper of the requested size and
    handed to :class:`~torchrl.envs.DMControlWrapper` (``DMControlEnv``'s
    parent class, which accepts a ready-made dm_control environment).

    Args:
        seed: seed of the task's random state (target position, initial arm
            pose). ``env.set_seed(s)`` re-seeds it later.
        image_size: height and width of the rendered frame, in pixels (>= 16).
        time_limit: episode length in simulated seconds (50 control steps per
            second); dm_control's default is 20 s.
        cheap_render: render without shadows, reflections and multisampling
            (see :func:`simplify_rendering`); about 20x cheaper on a CPU.
        camera_id: dm_control camera; 0 is the fixed top-down view.

    Returns:
        A :class:`~torchrl.envs.TransformedEnv` with float32 observations and
        actions; keys ``"pixels"``, ``"position"``, ``"velocity"``,
        ``"to_target"`` (privileged) and ``("observation", "state")``
        (``position`` and ``velocity``, 4 values). The reward is 1 while the
        fingertip touches the target, else 0.

    Raises:
        ImportError: if dm_control is not installed.
        ValueError: on a bad ``image_size`` or ``time_limit``.

    Examples:
        >>> env = make_reacher_env(seed=0, image_size=32, time_limit=0.1)
        >>> td = env.rollout(3)
        >>> td["pixels"].shape, td["pixels"].dtype, td["observation", "state"].shape
        (torch.Size([3, 32, 32, 3]), torch.uint8, torch.Size([3, 4]))
    """
    if isinstance(image_size, bool) or int(image_size) != image_size or image_size < 16:
        raise ValueError(f"make_reacher_env: image_size must be an integer >= 16, got {image_size!r}.")
    if not time_limit > 0:
        raise ValueError(f"make_reacher_env: time_limit must be > 0 seconds, got {time_limit!r}.")
    ensure_headless_gl()  # before dm_control imports mujoco's renderer
    try:
        from dm_control import suite
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError(
            "make_reacher_env needs dm_control: pip install -e '.[libero]' (it pins dm-control==1.0.34)."
        ) from err
    from torchrl.envs import DMControlWrapper

    dm_env = suite.load("reacher", "easy", task_kwargs={"random": int(seed), "time_limit": float(time_limit)})
    if cheap_render:
        simplify_rendering(dm_env.physics)
    base = DMControlWrapper(_pixel_wrapper(dm_env, int(image_size), camera_id))
    return TransformedEnv(base, Compose(
        DoubleToFloat(),
        CatTensors(in_keys=["position", "velocity"], out_key=STATE_KEY, del_keys=False),
    ))


class ReacherExpert(TensorDictModuleBase):
    """Scripted reacher controller that reads privileged state.

    The joint-space step towards the target is the damped least-squares
    inverse of the arm's 2x2 Jacobian applied to the fingertip-to-target
    offset; the torque is ``kp * step - kd * joint_velocity``, clipped to the
    actuator range [-1, 1]. Batched: any leading dimensions work.

    Args:
        kp: gain on the joint-space step.
        kd: gain on the joint velocities.
        damping: Tikhonov term of the least-squares inverse (keeps the step
            finite near the stretched-out singularity).
        position_key, velocity_key, to_target_key: input keys (joint angles,
            joint velocities, target minus fingertip in world x/y).
        action_key: where the action is written.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> expert = ReacherExpert()
        >>> td = TensorDict({"position": torch.zeros(1, 2), "velocity": torch.zeros(1, 2),
        ...                  "to_target": torch.tensor([[0.0, 0.1]])}, [1])
        >>> expert(td)["action"].round(decimals=2)  # target straight "up": both joints turn anticlockwise
        tensor([[0.9900, 0.4900]])
    """

    def __init__(
        self,
        kp: float = 3.0,
        kd: float = 0.3,
        damping: float = 1e-3,
        *,
        position_key: NestedKey = "position",
        velocity_key: NestedKey = "velocity",
        to_target_key: NestedKey = "to_target",
        action_key: NestedKey = ACTION_KEY,
    ) -> None:
        super().__init__()
        if kp <= 0 or kd < 0 or damping <= 0:
            raise ValueError(f"ReacherExpert: need kp > 0, kd >= 0, damping > 0; got {kp=}, {kd=}, {damping=}.")
        self.kp, self.kd, self.damping = float(kp), float(kd), float(damping)
        self.in_keys = [position_key, velocity_key, to_target_key]
        self.out_keys = [action_key]

    def act(self, position: torch.Tensor, velocity: torch.Tensor, to_target: torch.Tensor) -> torch.Tensor:
        """The clipped torque ``[*B, 2]`` for joint angles, velocities and target offset ``[*B, 2]``."""
        l1, l2 = REACHER_LINKS
        q1, q12 = position[..., 0], position[..., 0] + position[..., 1]
        # d(fingertip xy) / d(shoulder, wrist)
        jac = torch.stack([
            torch.stack([-l1 * q1.sin() - l2 * q12.sin(), -l2 * q12.sin()], -1),
            torch.stack([l1 * q1.cos() + l2 * q12.cos(), l2 * q12.cos()], -1),
        ], -2)
        eye = torch.eye(2, dtype=jac.dtype, device=jac.device)
        gram = jac @ jac.transpose(-1, -2) + self.damping * eye
        step = (jac.transpose(-1, -2) @ torch.linalg.solve(gram, to_target.to(jac.dtype)[..., None]))[..., 0]
        return (self.kp * step - self.kd * velocity).clamp(-1.0, 1.0)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        missing = [k for k in self.in_keys if tensordict.get(k, None) is None]
        if missing:
            raise KeyError(f"ReacherExpert: missing privileged input(s) {missing}; "
                           f"available keys: {sorted(map(str, tensordict.keys(True, True)))}.")
        action = self.act(*(tensordict.get(k) for k in self.in_keys))
        tensordict.set(self.out_keys[0], action)
        return tensordict
