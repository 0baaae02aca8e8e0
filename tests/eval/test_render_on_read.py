"""Render-only-when-read gives the same episode as rendering every step (slow: real LIBERO)."""
import pytest
import torch
from tensordict.nn import TensorDictModuleBase

pytest.importorskip("libero")

from torchrl.envs.utils import check_env_specs  # noqa: E402

from nowwam.envs import make_libero_env  # noqa: E402
from nowwam.eval import EvalTask  # noqa: E402
from nowwam.eval.runner import EpisodeRunner  # noqa: E402
from nowwam.keys import ACTION_CHUNK_KEY, IMAGE_KEY, STATE_KEY, WRIST_IMAGE_KEY  # noqa: E402

# one worker runs the module: the on-read episode of libero_goal task 0 is run once and shared
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("render_on_read")]

ENV_OPTIONS = {"max_steps": 40, "image_size": 32, "render_size": 64, "settle_steps": 3}


class PixelPolicy(TensorDictModuleBase):
    """A chunk policy whose actions depend on the pixels (a black frame would change them); logs what it read."""

    def __init__(self):
        super().__init__()
        self.in_keys, self.out_keys = [IMAGE_KEY, WRIST_IMAGE_KEY, STATE_KEY], [ACTION_CHUNK_KEY]
        self.reads = []

    def forward(self, td):
        image, wrist, state = td.get(IMAGE_KEY), td.get(WRIST_IMAGE_KEY), td.get(STATE_KEY)
        feature = torch.cat([image.float().mean((-1, -2)), wrist.float().mean((-1, -2))], -1) / 255  # [B, 6]
        chunk = torch.zeros(*state.shape[:-1], 16, 7)
        chunk[..., :6] = 0.5 * torch.sin(feature[..., None, :] * 40 + torch.arange(16.0)[:, None])
        chunk[..., 6] = 1.0 if len(self.reads) % 2 else -1.0
        self.reads.append((image.clone(), wrist.clone(), state.clone()))
        td.set(ACTION_CHUNK_KEY, chunk)
        return td


#: camera renders of a LIBERO reset nobody reads (2 cameras x: new observable + modify_observable
#: validation, the hard reset's observation, the init state's two observation passes)
UNREAD_RESET_RENDERS = 2 * 5


_EPISODES: dict[tuple[bool, bool], tuple] = {}


def _run(render_every_step, skip_reset_renders=True, counts=False):
    """One episode of libero_goal task 0 in this configuration (run once per module; the tests only read it)."""
    key = (bool(render_every_step), bool(skip_reset_renders))
    if key not in _EPISODES:
        _EPISODES[key] = _run_episode(*key)
    record, reads, skipped, rendered = _EPISODES[key]
    return (record, reads, skipped, rendered) if counts else (record, reads, skipped)


def _run_episode(render_every_step, skip_reset_renders):
    from nowwam.eval.tasks import make_task_env

    def env_fn(task, **options):
        env = make_task_env(task, **options)
        gate = env.base_env.sim_env.frames
        gate.skip_reset_renders = skip_reset_renders
        gate.rendered = gate.skipped = 0  # count the episode's renders, not the env construction's
        return env

    policy = PixelPolicy()
    runner = EpisodeRunner(policy, env_fn=env_fn, env_options=ENV_OPTIONS, render_every_step=render_every_step)
    try:
        record = runner.run(EvalTask("libero_goal", 0, episode=0, seed=3))
        gate = runner._env.base_env.sim_env.frames if runner._env is not None else None
        skipped = gate.skipped if gate is not None else None
        rendered = gate.rendered if gate is not None else None
    finally:
        runner.close()
    return record, policy.reads, skipped, rendered


def test_render_only_when_read_changes_nothing():
    always, reads_always, skipped_always = _run(render_every_step=True)
    on_read, reads_on_read, skipped_on_read = _run(render_every_step=False)
    assert always["error"] is None and on_read["error"] is None, (always["error"], on_read["error"])
    assert skipped_always == UNREAD_RESET_RENDERS and skipped_on_read > skipped_always  # the fast path really skipped
    # 2 cameras x (3 settle + 40 steps - 4 read observations (0, 12, 24, 36)) skipped, and the reset's unread ones
    assert skipped_on_read == 2 * (3 + 40 - 4) + UNREAD_RESET_RENDERS
    drop = {"time_s"}
    assert {k: v for k, v in always.items() if k not in drop} == {k: v for k, v in on_read.items() if k not in drop}
    assert len(reads_always) == len(reads_on_read) == 4  # policy steps 0, 12, 24, 36
    for (img_a, wrist_a, state_a), (img_b, wrist_b, state_b) in zip(reads_always, reads_on_read):
        assert img_a.float().mean() > 10  # a real frame, not a black one
        assert torch.equal(img_a, img_b) and torch.equal(wrist_a, wrist_b) and torch.equal(state_a, state_b)


def test_on_read_env_specs_and_schedule():
    env = make_libero_env("libero_goal", 0, image_size=32, render_size=64, settle_steps=2, max_steps=6, seed=0, read_every=3)
    try:
        gate = env.base_env.sim_env.frames
        assert gate.mode == "on_read" and gate.read_every == 3
        check_env_specs(env)
        td = env.reset()
        assert td["observation", "image"].float().mean() > 10  # policy step 0 is read: rendered
        rollout = env.rollout(6, auto_reset=False, tensordict=td)
        means = rollout["next", "observation", "image"].float().mean((-1, -2, -3))
        # steps 1..6: only step 3 and 6 are read (rendered); the others are black
        assert [bool(m > 10) for m in means] == [False, False, True, False, False, True]
    finally:
        env.close()


def test_videos_of_the_first_episode_only_keep_the_others_on_read(tmp_path):
    """``videos_per_task=1``: one episode per task films every frame, the next renders only what it reads."""
    from nowwam.eval.runner import video_keys

    tasks = [EvalTask("libero_goal", 0, episode=e, seed=3 + e) for e in (1, 0)]  # list order is not what decides
    policy = PixelPolicy()
    runner = EpisodeRunner(policy, env_options=ENV_OPTIONS, video_dir=tmp_path / "videos",
                           video_keys=video_keys(tasks, 1))
    try:
        gate = None
        skipped = []
        for task in tasks:
            record = runner.run(task)
            assert record["error"] is None, record["error"]
            gate = runner._env.base_env.sim_env.frames
            skipped.append(gate.skipped)
            if task.episode == 0:
                assert record.get("video") and not record.get("video_error")
            else:
                assert "video" not in record
    finally:
        runner.close()
    filmed_after = skipped[1] - skipped[0]  # the gate's counter is cumulative over the reused env
    # episode 1 (first, on read) skipped renders; episode 0 (filmed) none but its reset's unread ones
    assert skipped[0] > UNREAD_RESET_RENDERS and filmed_after == UNREAD_RESET_RENDERS
    assert list((tmp_path / "videos").glob("*")) and len(list((tmp_path / "videos").glob("*"))) == 1


def test_a_reset_renders_only_what_the_policy_reads():
    # the old reset rendered every camera 6 times (12 renders) before the first observation was read
    old, reads_old, _, rendered_old = _run(render_every_step=False, skip_reset_renders=False, counts=True)
    new, reads_new, _, rendered_new = _run(render_every_step=False, counts=True)
    assert old["error"] is None and new["error"] is None, (old["error"], new["error"])
    assert rendered_new == 2 * 4  # two cameras at the 4 observations read: the reset's one, then 12, 24, 36
    assert rendered_old - rendered_new == UNREAD_RESET_RENDERS
    drop = {"time_s"}
    assert {k: v for k, v in old.items() if k not in drop} == {k: v for k, v in new.items() if k not in drop}
    assert len(reads_old) == len(reads_new) == 4
    for (img_a, wrist_a, state_a), (img_b, wrist_b, state_b) in zip(reads_old, reads_new):
        assert img_a.float().mean() > 10
        assert torch.equal(img_a, img_b) and torch.equal(wrist_a, wrist_b) and torch.equal(state_a, state_b)


def test_without_settle_steps_the_init_state_frame_is_rendered_and_read():
    env = make_libero_env("libero_goal", 0, image_size=32, render_size=64, settle_steps=0, max_steps=6, seed=0,
                          read_every=3, init_state_mode="fixed")
    try:
        gate = env.base_env.sim_env.frames
        before = gate.rendered
        td = env.reset()
        assert gate.rendered - before == 2 and gate.last_rendered  # both cameras, once, for policy step 0
        assert td["observation", "image"].float().mean() > 10 and td["observation", "wrist_image"].float().mean() > 10
    finally:
        env.close()
