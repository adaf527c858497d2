# Table II ablation: LITE-2D trained without the frontier reward (r = r_g, lambda = 0).
base: lite2d.yaml
world:
  frontier_weight: 0.0
