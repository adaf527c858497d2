# A CPU proxy of the paper's floors: the procedural hm3d floors (50-110 m^2, M=480 = 24 m, 0.05 m
# cells) and 1000-frame episodes, with the CPU default's local map L=120 (6 m, so the global
# channels pool 4 x 4) and its small batch. ~15 min for 192 k frames on one core.
base: default.yaml
world:
  M: 480
  episode_frames: 1000
train:
  preset: hm3d
