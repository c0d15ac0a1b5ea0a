# Ablation: the absolute term alone.
defaults:
  - combined
  - _self_
lambda_rel: 0.0
