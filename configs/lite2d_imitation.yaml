# The shipped lite2d_imitation bundle (beyond the paper): LITE-2D with the patch-mixture goal head,
# trained by PPO plus imitation of the oracle frontier order (lite_jax.explorers.oracle_frontier_target,
# a privileged teacher that reads the true floor during training only; the policy sees what LITE-2D
# sees). The imitation weight falls linearly from 1 to 0 over the 30.2 M frames. The paper's setting
# otherwise (configs/lite2d.yaml). One H100: ~70,000 frames/s, ~8 minutes.
world:
  L: 240
  M: 480
  cell_size: 0.05
  frames_per_goal: 25
  episode_frames: 1000
  success_coverage: 0.95
ppo:
  num_envs: 256
  num_steps: 20
  epochs: 4
  minibatches: 4
  imitate: oracle_frontier
  imitate_frames: 30000000
train:
  policy: lite2d_mixture
  preset: hm3d
  floors: 1024
  refresh_every: 5
  iterations: 236         # 128,000 frames/iteration -> 30.2 M frames
  lr: 0.00025
  eval_floors: 0
