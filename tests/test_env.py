"""The pixel DMC env with natural backgrounds: real MuJoCo rendering at tiny sizes, a few steps each."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from dm_control import suite  # noqa: E402

from btrl.envs import TASKS, list_tasks, list_videos, make_env, resolve_task  # noqa: E402
from btrl.envs.preview import main as preview_main  # noqa: E402
from btrl.errors import ConfigError  # noqa: E402

SIZE = 32
# Plausible background fractions of a 32-px frame at reset, by task (agents are thin, the sky is large).
BACKGROUND_FRACTION = {"cheetah_run": (0.85, 0.99), "cartpole_swingup": (0.9, 0.995),
                       "walker_run": (0.8, 0.99), "pendulum_swingup": (0.95, 0.999),
                       "hopper_hop": (0.85, 0.995), "cup_catch": (0.95, 0.999)}


@pytest.fixture(scope="module")
def noise_folder(tmp_path_factory):
    """Four frame folders of random-noise frames: colourful, so every mask replaces something visibly."""
    root = tmp_path_factory.mktemp("noise")
    rng = np.random.default_rng(0)
    for v in range(4):
        (root / f"clip{v}").mkdir()
        for t in range(3):
            noise = rng.integers(0, 256, (SIZE, SIZE, 3), np.uint8)
            cv2.imwrite(str(root / f"clip{v}" / f"{t:03d}.png"), noise)
    return root


def run(env, actions, seed=0):
    """Observations and infos of reset(seed) followed by `actions`."""
    obs, info = env.reset(seed=seed)
    out = [(obs, info)]
    for action in actions:
        obs, _, _, _, info = env.step(action)
        out.append((obs, info))
    return out


def actions_for(env, n, seed=0):
    return np.random.default_rng(seed).uniform(-1, 1, (n,) + env.action_space.shape)


def test_task_names():
    names = list_tasks()
    assert set(TASKS) <= set(names) and "ball_in_cup_catch" in names and "humanoid_CMU_run" in names
    assert resolve_task("cup_catch") == resolve_task("ball_in_cup_catch") == ("ball_in_cup", "catch")
    assert resolve_task("point_mass_easy") == ("point_mass", "easy")
    with pytest.raises(ConfigError, match=r"unknown task 'cheeta_run' \(did you mean: cheetah_run.*valid"):
        make_env("cheeta_run")


@pytest.mark.parametrize("kwargs, match", [
    ({"mask": "green_key"}, "unknown mask"), ({"split": "test"}, "unknown split"),
    ({"size": 0}, "size must be"), ({"episode_length": 0}, "episode_length must be"),
    ({"background": "/nonexistent/videos"}, "does not exist"), ({"camera": 7}, "camera=7"),
    ({"mask": "none"}, "unknown mask"),  # 'none' only goes with background='none'
])
def test_make_env_rejects_bad_input(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        make_env("pendulum_swingup", **{"size": SIZE, **kwargs})


def test_spaces_info_and_render(noise_folder):
    env = make_env("cheetah_run", background=noise_folder, size=SIZE)
    obs, info = env.reset(seed=0)
    assert env.observation_space.shape == (SIZE, SIZE, 3) and env.observation_space.dtype == np.uint8
    assert obs.shape == (SIZE, SIZE, 3) and obs.dtype == np.uint8 and env.observation_space.contains(obs)
    assert env.action_space.shape == (6,)
    assert (env.action_space.low == -1).all() and (env.action_space.high == 1).all()
    assert set(info) >= {"state", "video", "frame"} and info["video"] in env.videos
    np.testing.assert_array_equal(info["state"], env.unwrapped.physics.get_state())
    obs, *_ = env.step(env.action_space.sample())
    assert np.array_equal(env.render(), obs)
    env.close()


@pytest.mark.filterwarnings("ignore:.*different from the unwrapped")  # checking the wrapper is the point
def test_gymnasium_env_checker(noise_folder):
    from gymnasium.utils.env_checker import check_env

    env = make_env("pendulum_swingup", background=noise_folder, size=16)
    check_env(env.unwrapped, skip_render_check=True)
    check_env(env, skip_render_check=True)
    assert env.metadata["render_fps"] == pytest.approx(25)  # control step 0.02 s x action repeat 2
    env.close()


@pytest.mark.parametrize("task", TASKS)
def test_segmentation_mask_replaces_exactly_skybox_and_floor(task, noise_folder):
    env = make_env(task, background=noise_folder, size=SIZE)
    clean = make_env(task, background="none", size=SIZE)
    (obs, info), (clean_obs, _) = env.reset(seed=0), clean.reset(seed=0)
    for action in [None] + list(actions_for(env, 2)):
        if action is not None:
            obs, _, _, _, info = env.step(action)
            clean_obs, *_ = clean.step(action)
        physics = env.unwrapped.physics
        # Independent check of the mask: dm_control's own segmentation render of the same state.
        seg = physics.render(SIZE, SIZE, camera_id=0, segmentation=True)
        floor = [physics.model.name2id(n, "geom") for n in ("floor", "ground")
                 if n in {physics.model.id2name(i, "geom") for i in range(physics.model.ngeom)}]
        assert len(floor) == 1
        is_floor = (seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM) & (seg[..., 0] == floor[0])
        expected = (seg[..., 0] == -1) | is_floor
        mask = env.unwrapped.background_mask
        np.testing.assert_array_equal(mask, expected)
        np.testing.assert_array_equal(obs[~mask], clean_obs[~mask])  # foreground: exactly the clean render
        np.testing.assert_array_equal(obs[mask], env.frames[info["frame"]][mask])  # background: the frame
        # Our persistent-scene renderer draws exactly what dm_control's own render does.
        np.testing.assert_array_equal(clean_obs, physics.render(SIZE, SIZE, camera_id=0))
    low, high = BACKGROUND_FRACTION[task]
    assert low <= mask.mean() <= high, mask.mean()
    env.close()
    clean.close()


def test_renderer_without_room_for_side_by_side_gives_the_same_images():
    from btrl.envs.dmc import DMCEnv, _Renderer

    env = DMCEnv("walker_run", size=16, segmentation=True)
    obs, _ = env.reset(seed=0)
    env.physics.model.vis.global_.offwidth = 16  # as for sizes > half the framebuffer: two reads
    renderer = _Renderer(env.physics, 16, 0, segmentation=True)
    assert not renderer._side_by_side
    np.testing.assert_array_equal(renderer.render(), obs)
    np.testing.assert_array_equal(renderer.mask, env.background_mask)
    renderer.close()
    env.close()


def test_seeding(noise_folder):
    env = make_env("cheetah_run", background=noise_folder, size=SIZE, seed=3)
    twin = make_env("cheetah_run", background=noise_folder, size=SIZE, seed=3)
    actions = actions_for(env, 4)
    first = run(env, actions, seed=3)
    for (a, ia), (b, ib) in zip(first, run(twin, actions, seed=3)):
        assert np.array_equal(a, b) and ia["video"] == ib["video"] and ia["frame"] == ib["frame"]
    other = run(env, actions, seed=4)
    assert not np.array_equal(first[0][1]["state"], other[0][1]["state"])
    assert any(not np.array_equal(a, b) for (a, _), (b, _) in zip(first, other))
    again = run(env, actions, seed=3)  # reset(seed=...) on a used env replays the episode
    assert all(np.array_equal(a, b) for (a, _), (b, _) in zip(first, again))
    env.close()
    twin.close()


def test_action_repeat_sums_rewards_and_counts_env_steps():
    env = make_env("walker_run", background="none", size=16, action_repeat=3, seed=5)
    raw = suite.load("walker", "run", task_kwargs={"random": 5})
    env.reset()
    raw.reset()
    for k, action in enumerate(actions_for(env, 3)):
        _, reward, *_ = env.step(action)
        expected = sum(raw.step(action).reward for _ in range(3))
        assert reward == pytest.approx(expected, rel=1e-12, abs=1e-12) and reward > 0
        assert env.unwrapped.env_steps == 3 * (k + 1)
    np.testing.assert_array_equal(env.unwrapped.physics.get_state(), raw.physics.get_state())
    env.close()


def test_episode_length_counts_env_steps_and_truncates():
    env = make_env("cartpole_swingup", background="none", size=16, action_repeat=2, episode_length=7)
    env.reset(seed=0)
    flags = [env.step(np.zeros(1))[2:4] for _ in range(4)]  # 2 + 2 + 2 + 1 env steps
    assert flags == [(False, False)] * 3 + [(False, True)]
    assert env.unwrapped.env_steps == 7
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(1))
    env.reset()
    assert env.unwrapped.env_steps == 0
    env.close()


def test_video_advances_one_frame_per_step_and_loops(noise_folder):
    env = make_env("pendulum_swingup", background=noise_folder, size=SIZE, seed=1)
    steps = run(env, actions_for(env, 7))
    frames = [info["frame"] for _, info in steps]
    assert [(b - a) % 3 for a, b in zip(frames, frames[1:])] == [1] * 7  # 3-frame clips loop
    assert len({info["video"] for _, info in steps}) == 1
    videos = {env.reset(seed=s)[1]["video"] for s in range(12)}
    assert len(videos) > 1 and videos <= set(env.videos)
    env.close()


def test_train_and_eval_use_disjoint_videos(noise_folder):
    train = make_env("pendulum_swingup", background=noise_folder, size=16, split="train")
    evaluation = make_env("pendulum_swingup", background=noise_folder, size=16, split="eval")
    assert train.videos and evaluation.videos and not set(train.videos) & set(evaluation.videos)
    assert set(train.videos) | set(evaluation.videos) == {f"clip{v}" for v in range(4)}
    assert list(train.videos) == list_videos(noise_folder, "train")
    assert {evaluation.reset(seed=s)[1]["video"] for s in range(5)} <= set(evaluation.videos)
    train.close()
    evaluation.close()


@pytest.mark.parametrize("mask", ["red_key", "blue_key"])
def test_colour_keys(mask, noise_folder):
    env = make_env("walker_run", background=noise_folder, size=SIZE, mask=mask)
    clean = make_env("walker_run", background="none", size=SIZE)
    (obs, info), (clean_obs, _) = run(env, [])[0], run(clean, [])[0]
    r, g, b = (clean_obs[..., c].astype(int) for c in range(3))
    background = r <= 100 if mask == "red_key" else (b > g) & (b > r)
    assert 0.5 < background.mean() < 0.99  # the blue sky and floor are keyed out, the orange walker kept
    np.testing.assert_array_equal(obs[~background], clean_obs[~background])
    np.testing.assert_array_equal(obs[background], env.frames[info["frame"]][background])
    env.close()
    clean.close()


def test_grayscale_background(noise_folder):
    env = make_env("hopper_hop", background=noise_folder, size=SIZE, grayscale=True)
    clean = make_env("hopper_hop", background="none", size=SIZE)
    (obs, _), (clean_obs, _) = run(env, [])[0], run(clean, [])[0]
    mask = env.unwrapped.background_mask
    assert (obs[mask][:, 0] == obs[mask][:, 1]).all() and (obs[mask][:, 1] == obs[mask][:, 2]).all()
    assert obs[mask].std() > 20  # real noise, in gray
    np.testing.assert_array_equal(obs[~mask], clean_obs[~mask])
    env.close()
    clean.close()


def test_builtin_background_and_preview(tmp_path):
    env = make_env("cartpole_swingup", size=16)
    _, info = env.reset(seed=0)
    assert info["video"] in list_videos("builtin", "train")
    env.close()
    out = tmp_path / "preview.png"
    preview_main(["--out", str(out), "--size", "16", "--tasks", "pendulum_swingup", "--frames", "2",
                  "--gap", "1"])
    image = cv2.imread(str(out))
    assert image is not None and image.shape[1] == (2 * 16 * 3 + 2 * 4) * 2
