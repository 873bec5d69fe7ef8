"""MetaWorld adapter, policies, rollout and the committed noise schedule (real simulator, real renderer)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco (metaworld does)

import json

import numpy as np
import pytest

pytest.importorskip("metaworld")
pytest.importorskip("mujoco")

from evta.envs.calibrate import DEFAULT_FRAME_SKIP  # noqa: E402
from evta.envs.metaworld import TASK_TEXT, MetaWorldEnv, make_env, task_text  # noqa: E402
from evta.envs.policies import (  # noqa: E402
    SCHEDULE_PATH,
    ExpertPolicy,
    NoisyExpertPolicy,
    Policy,
    load_schedule,
    rollout,
)
from evta.envs.tasks import DIFFICULTY, PRESET_TASKS, difficulty_of, resolve_tasks  # noqa: E402

TASK = "drawer-close-v3"


@pytest.fixture(scope="module")
def env():
    e = MetaWorldEnv(TASK, cameras=("corner", "gripperPOV"), size=32, max_steps=120, seed=0)
    yield e
    e.close()


@pytest.mark.metaworld
def test_observation_shapes_dtypes_and_spaces(env):
    obs, info = env.reset(seed=1)
    assert set(obs) == {"corner", "gripperPOV", "proprio", "state"} == set(env.observation_space.spaces)
    assert obs["corner"].shape == (32, 32, 3) and obs["corner"].dtype == np.uint8
    assert obs["gripperPOV"].shape == (32, 32, 3) and obs["gripperPOV"].dtype == np.uint8
    assert obs["state"].shape == (39,) and obs["state"].dtype == np.float32
    # proprio: the robot's own senses (hand xyz, gripper opening), a copy of the state's first entries
    assert obs["proprio"].shape == (4,) and obs["proprio"].dtype == np.float32
    np.testing.assert_array_equal(obs["proprio"], obs["state"][:4])
    assert env.observation_space.contains(obs)
    assert obs["corner"].std() > 5  # a real scene, not a blank frame
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs)
    assert isinstance(info["success"], bool) and isinstance(terminated, bool) and isinstance(truncated, bool)


@pytest.mark.metaworld
def test_corner_is_flipped_relative_to_raw_render(env):
    obs, _ = env.reset(seed=2)
    raw = env.render_camera("corner", raw=True)
    assert not np.array_equal(raw, obs["corner"])
    np.testing.assert_array_equal(raw[::-1], obs["corner"])
    # gripperPOV is upright as rendered
    np.testing.assert_array_equal(env.render_camera("gripperPOV", raw=True), obs["gripperPOV"])


@pytest.mark.metaworld
def test_reset_renders_the_new_scene_not_the_previous_one(env):
    first, _ = env.reset(seed=3)
    for _ in range(30):
        env.step(np.array([1.0, 1.0, 1.0, 1.0], np.float32))
    again, _ = env.reset(seed=3)
    np.testing.assert_array_equal(first["corner"], again["corner"])
    np.testing.assert_array_equal(first["state"], again["state"])


def test_state_only_env_has_no_images():
    e = MetaWorldEnv(TASK, cameras=(), max_steps=20, seed=0)
    obs, _ = e.reset(seed=0)
    assert set(obs) == {"proprio", "state"} == set(e.observation_space.spaces)
    assert e._renderer is None
    e.step(np.zeros(4, np.float32))
    assert e._renderer is None  # never built: no rendering cost
    e.close()


@pytest.mark.metaworld
def test_rlinf_metaworld_camera_config_renders_metaworlds_own_view_after_the_reset_steps():
    """The config's image is MetaWorld's own render of camera 2, moved and rotated 180 degrees, of the state
    after 16 zero-action steps; proprio is state[0:4]. (tests/test_rlinf_metaworld.py checks it against
    RLinf's env itself.)"""
    e = MetaWorldEnv(TASK, seed=0, max_steps=20, camera_config="rlinf-metaworld")
    obs, info = e.reset(seed=3)
    assert set(obs) == {"main", "proprio", "state"} == set(e.observation_space.spaces) and info["rendered"]
    assert obs["main"].shape == (480, 480, 3) and e.steps == 0 and e.max_steps == 20
    np.testing.assert_array_equal(obs["proprio"], obs["state"][:4])
    np.testing.assert_array_equal(e.sim.model.cam_pos[2], [0.75, 0.075, 0.7])
    assert e.sim.model.vis.quality.offsamples > 0  # MuJoCo's multisampling left on, unlike the fast renderer
    # by hand: MetaWorld's env with RLinf's gym.make arguments, reset on the same layout, 16 zero steps
    from evta.envs.metaworld import make_mt1
    ref = make_mt1(TASK, 0, 100, render_mode="rgb_array", camera_id=2)
    ref.unwrapped.model.cam_pos[2] = [0.75, 0.075, 0.7]
    ref.unwrapped.seed(3)
    ref.reset()
    for _ in range(16):
        state, *_ = ref.step(np.zeros(4))
    np.testing.assert_array_equal(obs["main"], ref.unwrapped.render()[::-1, ::-1])
    np.testing.assert_array_equal(obs["state"], state.astype(np.float32))
    obs, *_ = e.step(np.zeros(4, np.float32))
    assert e.steps == 1  # the reset steps are not episode steps
    with pytest.raises(ValueError, match="MetaWorld's own renderer"):
        e.render_camera("corner")
    ref.close()
    e.close()


def test_bad_arguments_are_rejected_with_the_task_named():
    with pytest.raises(ValueError, match="unknown camera config 'nope'.*rlinf-metaworld"):
        MetaWorldEnv(TASK, camera_config="nope")
    with pytest.raises(ValueError, match="leave cameras and size unset"):
        MetaWorldEnv(TASK, cameras=("corner",), camera_config="rlinf-metaworld")
    with pytest.raises(ValueError, match=r"max_steps must be in \[1, 484\].*16 of them on its reset"):
        MetaWorldEnv(TASK, max_steps=490, camera_config="rlinf-metaworld")
    with pytest.raises(ValueError, match="unknown camera"):
        MetaWorldEnv(TASK, cameras=("nope",))
    with pytest.raises(ValueError, match="max_steps"):
        MetaWorldEnv(TASK, cameras=(), max_steps=501)
    with pytest.raises(ValueError, match="unknown MetaWorld task"):
        task_text("fly-to-the-moon-v3")


@pytest.mark.metaworld
def test_render_every_renders_only_every_kth_and_the_terminal_step():
    e = MetaWorldEnv(TASK, cameras=("corner",), size=16, max_steps=7, seed=0, render_every=3)
    obs, info = e.reset(seed=0)
    assert info["rendered"] and obs["corner"].any()
    rendered = []
    for _ in range(7):
        obs, _, terminated, truncated, info = e.step(np.zeros(4, np.float32))
        rendered.append(info["rendered"])
        assert info["rendered"] == bool(obs["corner"].any())
    assert rendered == [False, False, True, False, False, True, True]  # steps 3, 6 and the cap at 7
    assert truncated and not terminated
    e.close()


def test_same_seed_gives_identical_episode_and_state_only_matches_rendered():
    rendered = MetaWorldEnv("push-v3", cameras=("corner",), size=16, max_steps=40, seed=0)
    state_only = MetaWorldEnv("push-v3", cameras=(), max_steps=40, seed=0)
    a = rollout(rendered, NoisyExpertPolicy("push-v3", 0.5, 0.3), seed=11)
    b = rollout(rendered, NoisyExpertPolicy("push-v3", 0.5, 0.3, seed=999), seed=11)  # rollout reseeds
    c = rollout(state_only, NoisyExpertPolicy("push-v3", 0.5, 0.3), seed=11)
    d = rollout(rendered, NoisyExpertPolicy("push-v3", 0.5, 0.3), seed=12)
    for key in a.observations:
        np.testing.assert_array_equal(a.observations[key], b.observations[key])
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.observations["state"], c.observations["state"])
    assert not np.array_equal(a.actions, d.actions)
    rendered.close()
    state_only.close()


def _layout(obs) -> tuple:
    """Object and goal positions after a reset (what differs between layouts)."""
    return tuple(np.round(np.r_[obs["state"][4:7], obs["state"][36:39]], 4).tolist())


def test_fresh_layouts_are_new_every_episode_and_still_a_function_of_the_seed():
    seeds = range(1000, 1060)
    by_kind = {}
    for kind in ("mt1", "fresh"):
        e = MetaWorldEnv("push-v3", cameras=(), max_steps=20, seed=0, layouts=kind)
        by_kind[kind] = [_layout(e.reset(seed=s)[0]) for s in seeds]
        assert _layout(e.reset(seed=1000)[0]) == by_kind[kind][0]  # the episode seed fixes the layout
        e.step(e.action_space.sample())
        assert e.steps == 1
        e.close()
    assert len(set(by_kind["mt1"])) <= 50 < len(seeds)  # MT1 repeats its 50 layouts
    assert len(set(by_kind["fresh"])) == len(seeds)
    # a fresh layout lies where MT1 draws its layouts (the same ranges), but is not one of them
    mt1 = np.array(by_kind["mt1"])
    fresh = np.array(by_kind["fresh"])
    assert (fresh.min(0) >= mt1.min(0) - 0.05).all() and (fresh.max(0) <= mt1.max(0) + 0.05).all()
    assert not set(by_kind["fresh"]) & set(by_kind["mt1"])
    with pytest.raises(ValueError, match="push-v3.*layouts"):
        MetaWorldEnv("push-v3", cameras=(), layouts="random")


def test_the_cached_layouts_build_the_env_gym_make_builds():
    """make_mt1 (layouts built once per process) against gym.make: same wrappers, same layout per
    episode seed, same states and rewards step by step, and a second env reuses the layouts."""
    import gymnasium as gym

    from evta.envs.metaworld import _mt1_layouts, make_mt1

    def chain(env):
        names = []
        while hasattr(env, "env"):
            names.append(type(env).__name__)
            env = env.env
        return names + [type(env).__name__]

    reference = gym.make("Meta-World/MT1", env_name="hammer-v3", seed=3, max_episode_steps=30,
                         disable_env_checker=True)
    ours = make_mt1("hammer-v3", 3, 30)
    assert chain(ours) == chain(reference)
    rng = np.random.default_rng(0)
    for episode_seed in (0, 7):
        a, _ = reference.reset(seed=episode_seed)
        b, _ = ours.reset(seed=episode_seed)
        np.testing.assert_array_equal(a, b)
        for _ in range(30):
            action = rng.uniform(-1, 1, 4).astype(np.float32)
            ra, rb = reference.step(action), ours.step(action)
            np.testing.assert_array_equal(ra[0], rb[0])
            assert ra[1:4] == rb[1:4]
            if ra[2] or ra[3]:
                break
        assert ra[3], "the outer TimeLimit ends the episode at max_episode_steps"
    hits = _mt1_layouts.cache_info().hits
    make_mt1("hammer-v3", 3, 30)
    assert _mt1_layouts.cache_info().hits == hits + 1
    assert make_mt1("hammer-v3", 4, 30).reset(seed=0)[0].tolist() != ours.reset(seed=0)[0].tolist()


def test_expert_succeeds_and_the_episode_ends_at_first_success():
    e = MetaWorldEnv(TASK, cameras=(), max_steps=150, seed=0)
    policy = ExpertPolicy(TASK)
    assert isinstance(policy, Policy)
    for seed in range(3):
        ep = rollout(e, policy, seed=seed)
        assert ep.success
        T = ep.meta["steps"]
        assert T < 150 and ep.num_frames == T + 1 and ep.actions.shape == (T, 4) and ep.meta["success_step"] == T
        assert ep.actions.dtype == np.float32 and np.abs(ep.actions).max() <= 1.0
        # Replaying the recorded actions: no success before step T, success at T.
        e.reset(seed=seed)
        flags = [e.step(a)[4]["success"] for a in ep.actions]
        assert flags[-1] and not any(flags[:-1])
        assert ep.task == TASK_TEXT[TASK] and ep.meta["env_name"] == TASK and ep.meta["task"] == TASK
        assert ep.meta["source"] == "metaworld" and ep.meta["policy"] == "expert" and ep.meta["seed"] == seed
    e.close()


@pytest.mark.metaworld
def test_frame_skip_stores_every_kth_frame_and_runs_a_success_on_to_the_next():
    e = MetaWorldEnv(TASK, cameras=("corner",), size=16, max_steps=120, seed=0, render_every=4)
    ep = rollout(e, ExpertPolicy(TASK), seed=0, frame_skip=4)
    T, first = ep.meta["steps"], ep.meta["success_step"]
    expected = list(range(0, T + 1, 4))
    assert ep.success and T % 4 == 0 and first <= T < first + 4
    assert first % 4  # this seed succeeds between two stored steps: the run-on is exercised
    assert ep.meta["frame_steps"] == expected
    assert ep.frame_skip == 4 and ep.num_frames == len(expected) and ep.actions.shape == (T, 4)
    assert all(frame.any() for frame in ep.observations["corner"])  # every stored frame was rendered
    # The stored frames are the env's frames at those steps (replaying the actions, rendering every step).
    every = MetaWorldEnv(TASK, cameras=("corner",), size=16, max_steps=120, seed=0)
    frames = [every.reset(seed=0)[0]["corner"]] + [every.step(a)[0]["corner"] for a in ep.actions]
    np.testing.assert_array_equal(np.stack(frames)[expected], ep.observations["corner"])
    # Up to the first success it is the episode that stores every step.
    full = rollout(every, ExpertPolicy(TASK), seed=0)
    assert full.meta["steps"] == first and full.success
    np.testing.assert_array_equal(full.actions, ep.actions[:first])
    every.close()
    with pytest.raises(ValueError, match="render_every"):
        rollout(e, ExpertPolicy(TASK), seed=0, frame_skip=2)
    e.close()


@pytest.mark.metaworld
def test_stepping_on_after_the_first_success():
    """The gym view of the run-on: terminated from the first success on, renders on the grid only."""
    e = MetaWorldEnv(TASK, cameras=("corner",), size=16, max_steps=120, seed=0, render_every=4)
    ep = rollout(MetaWorldEnv(TASK, cameras=(), max_steps=120, seed=0), ExpertPolicy(TASK), seed=0)
    first = ep.meta["success_step"]
    assert first % 4
    e.reset(seed=0)
    for action in ep.actions[:-1]:
        _, _, terminated, truncated, info = e.step(action)
        assert not terminated and not truncated and e.success_step is None
    _, _, terminated, truncated, info = e.step(ep.actions[-1])
    assert terminated and not truncated and e.success_step == first
    assert info["success"] and info["rendered"]  # the first success renders: a gym episode ends there
    for t in range(first + 1, first + 9):
        obs, _, terminated, truncated, info = e.step(np.zeros(4, np.float32))
        assert terminated and not truncated and e.success_step == first
        assert info["rendered"] == (t % 4 == 0) == bool(obs["corner"].any())
    e.reset(seed=0)
    assert e.success_step is None
    e.close()


def test_noisy_policy_validates_and_perturbs():
    with pytest.raises(ValueError, match="random_action_prob"):
        NoisyExpertPolicy(TASK, random_action_prob=1.5)
    obs = {"state": np.zeros(39, np.float32)}
    expert = ExpertPolicy(TASK).act(obs)
    random_policy = NoisyExpertPolicy(TASK, random_action_prob=1.0, seed=0)
    acts = np.stack([random_policy.act(obs) for _ in range(50)])
    assert acts.dtype == np.float32 and acts.shape == (50, 4) and np.abs(acts).max() <= 1
    assert np.abs(acts - expert).max() > 0.5
    np.testing.assert_array_equal(NoisyExpertPolicy(TASK).act(obs), expert)  # no noise = expert


def test_difficulty_split_and_presets():
    all_tasks = [t for level in DIFFICULTY.values() for t in level]
    assert len(all_tasks) == len(set(all_tasks)) == 50 == len(TASK_TEXT)
    assert [len(DIFFICULTY[k]) for k in ("easy", "medium", "hard", "very_hard")] == [28, 11, 6, 5]
    levels = [difficulty_of(t) for t in PRESET_TASKS["demo"]]
    for level, least in {"easy": 2, "medium": 2, "hard": 1, "very_hard": 1}.items():
        assert levels.count(level) >= least
    full = [difficulty_of(t) for t in PRESET_TASKS["full"]]
    assert all(full.count(level) >= 2 for level in DIFFICULTY)
    assert set(PRESET_TASKS["smoke"]) <= set(DIFFICULTY["easy"])
    assert resolve_tasks(["smoke", TASK, "push-v3"]) == [TASK, "push-v3"]


def test_calibrated_schedule_covers_presets_with_mixed_rates():
    schedule = load_schedule()
    raw = json.loads(SCHEDULE_PATH.read_text())
    assert raw["calibration"]["episodes_per_setting"] >= 20
    for task in {t for tasks in PRESET_TASKS.values() for t in tasks}:
        entry = schedule[task]
        assert 0.3 <= entry["success_rate"] <= 0.7, (task, entry["success_rate"])
        assert entry["episodes"] >= 20 and len(entry["validation_seeds"]) == entry["episodes"]
        assert 0 <= entry["random_action_prob"] <= 1 and entry["noise_std"] >= 0
        assert entry["max_steps"] <= 200
        assert entry["max_steps"] % DEFAULT_FRAME_SKIP == 0  # the benchmark's frame skip: episodes end on a stored step
        policy = NoisyExpertPolicy.calibrated(task)
        assert policy.random_action_prob == entry["random_action_prob"]
        assert policy.fault_prob == entry.get("fault_prob", 0.0) and policy.fault_onset == entry.get("fault_onset", 0)
    assert make_env(TASK, cameras=()).max_steps == schedule[TASK]["max_steps"]


def test_perception_fault_shifts_what_the_expert_sees_from_its_onset():
    with pytest.raises(ValueError, match="fault_prob"):
        NoisyExpertPolicy(TASK, fault_prob=-0.1)
    with pytest.raises(ValueError, match="fault_scale"):
        NoisyExpertPolicy(TASK, fault_scale=float("nan"))
    state = np.arange(39, dtype=np.float64)
    faulty = NoisyExpertPolicy(TASK, fault_prob=1.0, fault_scale=0.2, fault_onset=5, seed=3)
    onset, offset = faulty.fault_step, faulty.fault_offset
    assert 0 <= onset <= 5 and 0.1 <= np.linalg.norm(offset) <= 0.2 and offset[2] == 0
    for step in range(8):
        seen = faulty.perceived(state)
        if step < onset:
            np.testing.assert_array_equal(seen, state)
        else:  # objects and goal move, the hand does not
            np.testing.assert_allclose(seen[36:39] - state[36:39], offset)
            np.testing.assert_allclose(seen[4:7] - state[4:7], offset)
            np.testing.assert_array_equal(seen[:4], state[:4])
        faulty.act({"state": state.astype(np.float32)})
    assert NoisyExpertPolicy(TASK, fault_prob=0.0, seed=3).fault_step is None
    # The fault has its own random stream: per-step noise is the same with and without it (before onset).
    a = NoisyExpertPolicy(TASK, noise_std=0.3, seed=1)
    b = NoisyExpertPolicy(TASK, noise_std=0.3, fault_prob=1.0, fault_onset=1000, seed=1)
    obs = {"state": state.astype(np.float32)}
    np.testing.assert_array_equal(np.stack([a.act(obs) for _ in range(5)]), np.stack([b.act(obs) for _ in range(5)]))


@pytest.mark.metaworld
def test_a_perception_fault_makes_the_expert_fail_away_from_success():
    env = MetaWorldEnv("push-v3", cameras=(), max_steps=110, seed=0)
    clean = rollout(env, NoisyExpertPolicy("push-v3", seed=0), seed=0)
    faulty = rollout(env, NoisyExpertPolicy("push-v3", fault_prob=1.0, fault_scale=0.2, seed=0), seed=0)
    assert clean.success and not faulty.success
    assert faulty.meta["fault_step"] == 0 and clean.meta["fault_step"] is None
    # It failed by putting the puck somewhere else, not by running short of time next to the goal.
    puck, goal = faulty.observations["state"][-1][4:7], faulty.observations["state"][-1][36:39]
    assert np.linalg.norm((puck - goal)[:2]) > 0.08
    env.close()


@pytest.mark.metaworld
def test_calibrate_fault_mode_tunes_the_fault_chance():
    from evta.envs.calibrate import FAULT_DEFAULTS, calibrate_task

    entry = calibrate_task("reach-v3", episodes=8, band=(0.2, 0.8), tolerance=0.15, validate_tolerance=0.3,
                           max_iters=4, log=lambda *_: None)
    assert entry["mode"] == "fault" and 0.0 < entry["fault_prob"] <= 1.0
    assert {k: entry[k] for k in FAULT_DEFAULTS} == FAULT_DEFAULTS
    assert 0 < entry["fault_onset"] <= entry["expert_median_steps"]
    assert 0.2 <= entry["success_rate"] <= 0.8
    assert all("fault_prob" in h for h in entry["search"])
    with pytest.raises(ValueError, match="mode"):
        calibrate_task("reach-v3", mode="bogus")
