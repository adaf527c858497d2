# ANS Global (Chaplot et al. 2020), the paper's learned baseline, in the paper's setting.
base: lite2d.yaml
train:
  policy: ans_global
