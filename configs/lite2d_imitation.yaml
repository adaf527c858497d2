# The shipped lite2d_imitation bundle (beyond the paper): LITE-2D with the patch-mixture goal head,
# trained by PPO plus imitation of the oracle frontier order (lite_jax.explorers.oracle_frontier_target,
# a privileged teacher that reads the true floor during training only; the policy sees what LITE-2D
# sees). The imitation weight falls linearly from 1 to 0 over the 30.2 M frames; otherwise the
# paper's setting. One H100: ~70,000 frames/s, ~8 minutes.
base: lite2d.yaml
ppo:
  imitate: oracle_frontier
  imitate_frames: 30000000
train:
  policy: lite2d_mixture
  iterations: 236         # 128,000 frames/iteration -> 30.2 M frames
  eval_floors: 0
