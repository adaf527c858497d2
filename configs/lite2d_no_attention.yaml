# Table II ablation: LITE-2D without the attention encoder (flattened CNN features).
base: lite2d.yaml
train:
  policy: lite2d_no_attention
