# The paper's setting (section VI-B): L=240, M=480, 0.05 m cells, 25 frames per global goal,
# 1000-frame episodes, success at 95% coverage, 15 M frames; procedural hm3d training floors.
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
  minibatches: 4           # must divide num_steps: every minibatch holds 5 steps of every env
train:
  policy: lite2d
  preset: hm3d
  floors: 1024
  refresh_every: 5
  iterations: 118         # 256 envs x 20 decisions x 25 frames = 128,000 frames/iteration -> 15.1 M frames
  lr: 0.00025
