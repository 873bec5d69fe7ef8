# The reward section of an RLinf MetaWorld config (e.g. examples/embodiment/config/metaworld_50_ppo_openpi.yaml)
# with an evta success-probability reward: r = p - 1, anchored at success.
#
# 1. Collect what RLinf's MetaWorld env shows its policy (camera 2 moved, 480x480, rotated 180 degrees, stored
#    as `main`, RLinf's states = state[0:4] stored as `proprio`, first observation after RLinf's 16
#    zero-action reset steps), one stored frame per 5-step action chunk, and train on it:
#      evta collect --out store/ --tasks push-v3 --camera-config rlinf-metaworld --frame-skip 5 --max-steps 100
#      evta train --store store/ --out ckpt/ --window 5 --stride 5
#    The default observation set (cameras+proprio) reads `main` and `proprio`; the plug-in's default key map
#    gives them RLinf's main_images and states, so no obs_key_map is needed.
# 2. Register the model type in the reward worker's process: call
#      from evta.integrations.rlinf import register_with_rlinf; register_with_rlinf()
#    or add the class itself to reward_model_registry in rlinf/models/embodiment/reward/__init__.py.
# 3. Merge this section into the RLinf config; everything else stays as in the base config.
#    Stock RLinf keeps one history entry per action chunk (actor.model.num_action_chunks = 5 env steps in
#    RLinf's MetaWorld configs), so the checkpoint's stride must be a multiple of 5 (the plug-in refuses one
#    that is not). The model reads its task text as it was trained: evta's instruction for each task; map
#    RLinf's descriptions onto them with task_map below (one entry per task of the run).

cluster:
  component_placement:
    reward: 0-0                     # place the reward worker (one GPU or CPU slot) like actor/env/rollout

reward:
  use_reward_model: True
  group_name: "RewardGroup"
  reward_mode: history_buffer       # the worker receives each env's recent frames
  reward_weight: 1.0
  env_reward_weight: 0.0            # evta's anchoring already gives 0 at success and after it
  model:
    model_type: evta
    model_path: /path/to/evta/checkpoint     # a directory written by RewardModel.save_pretrained
    device: cuda
    success_anchoring: True         # first-success step and later steps get 0 (until dones reset the env)
    resize_images: False            # the store's frames are RLinf's 480x480: no resizing
    max_batch: 256                  # windows per model call
    per_frame_history: False        # stock RLinf: one entry per chunk, actor.model.num_action_chunks steps apart
    task_map:                       # RLinf's task description -> evta's instruction the checkpoint was trained with
      "Push the puck to a goal": "push the puck to the goal"
    history_buffer_name: history_window
    history_buffers:
      history_window:
        history_size: 5             # entries: >= (w - 1) * s / c + 1 = 5 for w=5, s=5, c=5
        input_interval: 1           # score every chunk
        history_keys: [main_images, states]
        input_on_done: True         # score the terminal chunk too
