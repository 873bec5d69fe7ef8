# The reward section of an RLinf embodied config (e.g. a LIBERO GRPO/PPO config under
# examples/embodiment/config/) with an evta success-probability reward: r = p - 1, anchored at success.
#
# 1. Train and save an evta model on LIBERO rollouts whose keys match the obs_key_map below
#    (main = third-person camera, wrist = wrist camera):
#      evta import --format hdf5 rollouts/ --out store/        # or --format lerobot / robomimic
#      evta train --store store/ --out ckpt/ ...
# 2. Register the model type in the reward worker's process: call
#      from evta.integrations.rlinf import register_with_rlinf; register_with_rlinf()
#    or add the class itself to reward_model_registry in rlinf/models/embodiment/reward/__init__.py:
#      from evta.integrations.rlinf import EvtaRewardModel
#      reward_model_registry = {..., "evta": EvtaRewardModel}
# 3. Merge this section into the RLinf config; everything else stays as in the base config.
#    Windows are in env steps. Stock RLinf keeps one history entry per action chunk
#    (actor.model.num_action_chunks env steps apart), so a w=5, s=2 checkpoint needs 1-step chunks or
#    an env worker that keeps every frame (the paper authors' overlay), declared below with
#    per_frame_history: True. Without it the plug-in refuses a stride the chunk length cannot serve.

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
    resize_images: False            # True: resize frames to the checkpoint's image size
    max_batch: 256                  # windows per model call
    per_frame_history: True         # the env worker keeps every frame (the authors' overlay); with stock
                                    # RLinf set False and use num_action_chunks that divide the stride
    obs_key_map:                    # RLinf observation key -> evta observation key
      main_images: main
      wrist_images: wrist
    history_buffer_name: history_window
    history_buffers:
      history_window:
        history_size: 9             # entries: >= (w - 1) * s / c + 1 = 9 for w=5, s=2 per frame
        input_interval: 1           # score every step (unset, RLinf uses history_size: a per-frame history
                                    # then holds the last window's p̂ between scored calls)
        history_keys: [main_images, wrist_images]
        input_on_done: True         # score the terminal step too

env:
  train:
    max_episode_steps: 240          # the paper: libero_spatial/object 240, goal 320, libero_10 480
    # The env must expose the wrist camera as wrist_images for the key map above (RLinf's LIBERO env
    # config has num_images_in_input; check that your policy/env config provides both views).
