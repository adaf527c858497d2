# The CPU default of `python train.py`: small procedural flats (20-45 m^2, M=240 = 12 m),
# local map L=120, the paper's 25 frames per goal and 1000-frame episodes. Minutes on 2 cores.
world:
  L: 120
  M: 240
  episode_frames: 500     # 20 decisions: short enough that where the goals go matters
ppo:
  num_envs: 16
  num_steps: 8
  epochs: 4
  minibatches: 4
train:
  policy: lite2d
  preset: small
  floors: 64
  iterations: 60
