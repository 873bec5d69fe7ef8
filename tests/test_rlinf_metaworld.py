"""The ``rlinf-metaworld`` camera config against RLinf's own MetaWorld env, and a model trained on a store
collected with it, served by the plug-in under RLinf's MetaWorld config (real simulator, real rendering,
RLinf 0.3.0's ``rlinf.envs.metaworld.MetaWorldEnv`` and ``HistoryManager``).

RLinf's env as installed needs two things it does not ship or declare: its subprocess vector env imports
the legacy ``gym`` package (only for type hints and a shared-memory path RLinf's MetaWorld env never takes),
and ``MetaWorldBenchmark`` reads ``rlinf/envs/metaworld/metaworld_config.json``, which the 0.3.0 wheel lacks.
:func:`rlinf_rollout` gives the first ``gymnasium`` under that name when ``gym`` is missing, and the second a
one-task file in that format (RLinf's own loader reads it; RLinf's own entry for the task); everything else
is RLinf's code as installed.

Layouts: RLinf draws a reset state id per env and splits it into a task id (id // 10 for metaworld_50) and
a trial id, but the trial id never reaches MetaWorld: each env process builds ``Meta-World/MT1`` with no
seed, so its 50 layouts come from the process's global NumPy state and each reset picks one with the env's
own unseeded RNG. The test pins both the way evta's ``(construction seed S, episode seed E)`` does: the
global NumPy state seeded with S when RLinf's env processes fork (MT1 then builds the 50 layouts of
``MT1(task, seed=S)``), and the env's RNG set to ``np_random(E)`` through RLinf's ``set_env_attr``.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco (metaworld does)

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

pytest.importorskip("metaworld")
pytest.importorskip("mujoco")
torch = pytest.importorskip("torch")
OmegaConf = pytest.importorskip("omegaconf").OmegaConf

from evta import Episode  # noqa: E402
from evta.data.collect import collect  # noqa: E402
from evta.data.store import EpisodeStore  # noqa: E402
from evta.envs.metaworld import RLINF_METAWORLD, MetaWorldEnv, task_text  # noqa: E402
from evta.envs.policies import make_policy  # noqa: E402

TASK = "push-v3"
RLINF_DESCRIPTION = "Push the puck to a goal"  # RLinf's metaworld_config.json entry for push-v3
EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "rlinf" / "evta_reward_metaworld.yaml"
# The parts of RLinf's examples/embodiment/config/metaworld_50_ppo_openpi.yaml (and env/metaworld_50.yaml)
# that the plug-in and RLinf's MetaWorld env read.
RLINF_METAWORLD_CONFIG = {
    "env": {"train": {"env_type": "metaworld", "task_suite_name": "metaworld_50", "auto_reset": False,
                      "ignore_terminations": False, "max_steps_per_rollout_epoch": 100, "max_episode_steps": 100,
                      "use_rel_reward": True, "reward_coef": 1.0, "is_eval": False, "seed": 0, "group_size": 1,
                      "use_fixed_reset_state_ids": False, "use_ordered_reset_state_ids": False,
                      "video_cfg": {"save_video": False}, "total_num_envs": 64}},
    "actor": {"model": {"num_action_chunks": 5, "action_dim": 4}},
    "reward": {"use_reward_model": False},
}


def rlinf_rollout(actions_path: str, out_path: str) -> None:
    """In a fresh process (RLinf forks its env processes, and a fork of a process that has rendered can
    deadlock in the GL driver): RLinf's MetaWorld env on the layout and actions in ``actions_path``; saves
    its ``main_images``, ``states`` and ``task_descriptions`` at reset and after every step to ``out_path``."""
    import importlib
    import tempfile

    import gymnasium
    from gymnasium.utils import seeding

    given = np.load(actions_path)
    try:
        importlib.import_module("gym")
    except ImportError:
        sys.modules["gym"] = gymnasium
    package = importlib.import_module("rlinf.envs.metaworld")
    # One task, so that it is task 0, which RLinf's env processes start on (another would rebuild its env).
    config = Path(tempfile.mkdtemp()) / "metaworld_config.json"
    config.write_text(json.dumps({"TASK_DESCRIPTIONS": {TASK: RLINF_DESCRIPTION}}))
    load = package.load_prompt_from_json
    package.load_prompt_from_json = lambda _path, key: load(str(config), key)
    cls = importlib.import_module("rlinf.envs.metaworld.metaworld_env").MetaWorldEnv
    cfg = OmegaConf.create({**RLINF_METAWORLD_CONFIG["env"]["train"], "is_eval": True})
    np.random.seed(int(given["construction_seed"]))  # the forked env process builds MT1's layouts from this
    env = cls(cfg, num_envs=1, seed_offset=0, total_num_processes=1, worker_info=None)
    env.env.set_env_attr("np_random", seeding.np_random(int(given["episode_seed"]))[0])
    trial = 3  # any trial id of task 0: RLinf never passes it on
    obs, _ = env.reset(reset_state_ids=np.array([0 * env.task_num_trials + trial]))
    images, states = [obs["main_images"][0].numpy()], [obs["states"][0].numpy()]
    assert obs["main_images"].dtype == torch.uint8 and obs["states"].dtype == torch.float32
    for action in given["actions"]:
        obs, *_ = env.step(action[None])
        images.append(obs["main_images"][0].numpy())
        states.append(obs["states"][0].numpy())
    env.env.close()
    np.savez(out_path, main_images=np.stack(images), states=np.stack(states),
             task_descriptions=np.array(obs["task_descriptions"]))


@pytest.mark.metaworld
@pytest.mark.slow
def test_rlinf_metaworld_config_gives_rlinfs_observations_bit_for_bit(tmp_path):
    """Same layout, same actions: RLinf's ``main_images`` and ``states`` equal evta's ``main`` and ``proprio``
    at reset (after RLinf's 16 zero-action steps) and after each of 12 scripted-expert steps."""
    import subprocess

    pytest.importorskip("rlinf", reason="RLinf is not installed (pip install 'evta[rlinf]')")
    if multiprocessing.get_all_start_methods()[0] != "fork":
        pytest.skip("pinning RLinf's layouts needs its env processes forked")
    seed, episode = 7, 12345
    env = MetaWorldEnv(TASK, seed=seed, camera_config="rlinf-metaworld", max_steps=100)
    try:
        # the comparison can fail: another episode seed is another layout, and other pixels
        other = env.reset(seed=episode + 1)[0]["main"]
        obs, _ = env.reset(seed=episode)
        assert obs["main"].shape == (480, 480, 3) and obs["main"].dtype == np.uint8
        assert not np.array_equal(other, obs["main"])
        policy = make_policy("expert", TASK, seed=0)
        policy.reset(0)
        observations, actions = [obs], []
        for _ in range(12):  # the float32 actions evta's rollouts record, as RLinf passes its policy's actions
            actions.append(np.asarray(policy.act(obs), dtype=np.float32))
            obs, *_ = env.step(actions[-1])
            observations.append(obs)
    finally:
        env.close()
    assert np.abs(observations[-1]["proprio"][:3] - observations[0]["proprio"][:3]).max() > 0.01  # the hand moved
    np.savez(tmp_path / "actions.npz", actions=np.stack(actions), construction_seed=seed, episode_seed=episode)
    run = subprocess.run([sys.executable, __file__, str(tmp_path / "actions.npz"), str(tmp_path / "rlinf.npz")],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    rlinf = np.load(tmp_path / "rlinf.npz")
    assert list(rlinf["task_descriptions"]) == [RLINF_DESCRIPTION]
    assert rlinf["main_images"].shape == (13, 480, 480, 3)
    for step, obs in enumerate(observations):
        np.testing.assert_array_equal(rlinf["main_images"][step], obs["main"], err_msg=f"step {step}")
        np.testing.assert_array_equal(rlinf["states"][step], obs["proprio"], err_msg=f"step {step}")


# ---------------------------------------------------------------------- train on the config, serve in RLinf
WINDOW, STRIDE, CHUNK = 3, 5, 5  # env steps; RLinf's MetaWorld configs step 5-action chunks


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny model trained on a tiny store collected with ``--camera-config rlinf-metaworld``, saved."""
    from evta.training.config import TrainConfig
    from evta.training.trainer import train

    root = tmp_path_factory.mktemp("rlinf-metaworld")
    store = collect(root / "store", [TASK], policy="expert", episodes_per_task=2, workers=1, frame_skip=CHUNK,
                    max_steps=20, camera_config="rlinf-metaworld", progress=False)
    torch.manual_seed(0)
    model = train(store, TrainConfig(method="td", epochs=1, window=WINDOW, stride=STRIDE, text_encoder="hash",
                                     d_model=16, n_layers=1, conv_channels=(4, 8), batch_size=8,
                                     progress_bar=False, anchor_every=CHUNK))
    model.save_pretrained(root / "ckpt")
    return store, root / "ckpt"


@pytest.mark.metaworld
@pytest.mark.slow
def test_a_model_trained_on_the_config_is_served_under_rlinfs_metaworld_config(trained):
    """The example's reward section on RLinf's MetaWorld config builds the plug-in with its default key map
    (main_images -> main, states -> proprio); fed RLinf-shaped observations chunk by chunk through RLinf's
    HistoryManager, it scores each env with the model's own p̂ on the same env-step window."""
    from evta.integrations.rlinf import EvtaRewardModel
    from evta.models.factory import load_model

    history_manager = pytest.importorskip("rlinf.workers.env.history_manager")
    store, path = trained
    assert EpisodeStore(store.root)[0].meta["camera_config"] == "rlinf-metaworld"
    cfg = OmegaConf.merge(OmegaConf.create(RLINF_METAWORLD_CONFIG), OmegaConf.load(EXAMPLE))
    cfg.reward.model.model_path = str(path)
    cfg.reward.model.device = "cpu"
    assert cfg.env.train.max_episode_steps == 100 and cfg.actor.model.num_action_chunks == CHUNK
    rm = EvtaRewardModel(cfg.reward.model)
    model = load_model(path)
    assert rm.key_map == {"main_images": "main", "states": "proprio"}
    assert rm.steps_per_entry == CHUNK and rm.entry_stride == STRIDE // CHUNK

    episodes = [store[0], store[1]]  # frames at env steps 0, 5, ..., 20 (one per chunk, as RLinf keeps them)
    tasks = [task_text(TASK)] * 2  # the instruction the model was trained on
    history = history_manager.HistoryManager(cfg.reward, num_envs=2)
    chunks = episodes[0].num_frames - 1
    for chunk in range(1, chunks + 1):  # RLinf keeps no history entry for the reset observation
        step_obs = {"main_images": torch.from_numpy(np.stack([e.observations["main"][chunk] for e in episodes])),
                    "states": torch.from_numpy(np.stack([e.observations["proprio"][chunk] for e in episodes])),
                    "task_descriptions": tasks}
        assert step_obs["main_images"].shape == (2, *RLINF_METAWORLD.size, 3)
        assert step_obs["main_images"].dtype == torch.uint8 and step_obs["states"].shape == (2, 4)
        history.append_to_history_entries(step_obs)
        dones = torch.tensor([chunk == chunks] * 2)
        history_input, _ = history.build_history_input(dones)
        rewards = rm.compute_reward({"history_input": history_input, "task_descriptions": tasks, "dones": dones,
                                     "env_infos": {}})
        for env, episode in enumerate(episodes):
            seen = Episode(task=tasks[env], success=False, frame_skip=CHUNK,
                           observations={k: episode.observations[k][1:chunk + 1] for k in ("main", "proprio")})
            want = float(model.predict(seen, anchors=np.array([chunk - 1]))[0])
            assert rm.last_success_probability[env] == pytest.approx(want, abs=1e-5), (chunk, env)
            assert rewards[env].item() == pytest.approx(want - 1.0, abs=1e-5)


if __name__ == "__main__":
    rlinf_rollout(sys.argv[1], sys.argv[2])
