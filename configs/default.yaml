# The CPU default of `python train.py`: small procedural flats (20-45 m^2, M=240 = 12 m), a 4 m
# local map (L=80), the paper's 25 frames per goal, 500-frame episodes, under 10 minutes on 2 cores.
# Not the paper's recipe (configs/lite2d.yaml): LITE-2D with the patch-mixture goal head, trained
# by PPO plus imitation of the oracle frontier order (a teacher that reads the true floor, in
# training only; the policy sees what LITE-2D sees), its weight falling from 1 to 0 over the run.
world:
  L: 80
  M: 240
  episode_frames: 500     # 20 decisions: short enough that where the goals go matters
ppo:
  num_envs: 16
  num_steps: 8
  epochs: 4
  minibatches: 4
  imitate: oracle_frontier
  imitate_frames: 128000  # the whole run
train:
  policy: lite2d_mixture
  preset: small
  floors: 64
  iterations: 40          # 16 envs x 8 decisions x 25 frames = 3,200 frames/iteration -> 128 k frames
