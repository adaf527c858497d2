# Table II ablation: LITE-2D without the orientation embedding.
base: lite2d.yaml
train:
  policy: lite2d_no_orientation
