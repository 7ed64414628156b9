# @package _global_
# python recipes/oes_maniskill.py +experiment=long_centered : 20 updates with the ES baseline on J
# (oes.feedback_baseline=mean: each trajectory weighted by J - mean_Omega J) at a constant Adam 3e-5,
# the best policy by online success kept (run_dir/oes_actor_best.pt) and evaluated beside the last one,
# every step judged, the last one too. README, "The ES baseline at Adam 3e-5 from the start".
# Differs from +experiment=long only in the lr (3e-5 throughout instead of 1e-4 then 3e-5 after 12)
# and the baseline; the same baseline at 1e-4 then 3e-5 overshot on seed 9 (README, "The ES baseline on J").
oes:
  num_updates: 20
  lr: 3.0e-5
  lr_schedule: constant
  feedback_baseline: mean
  keep_best: true
  actor_checkpoints: [12, 16]
  step_check:
    final: true
eval:
  every: 4
