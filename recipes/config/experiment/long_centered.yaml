# @package _global_
# python recipes/oes_maniskill.py +experiment=long_centered : +experiment=long (20 updates, the best policy
# by online success kept as run_dir/oes_actor_best.pt and evaluated beside the last one, every step judged,
# the last one too) with the ES baseline on J (oes.feedback_baseline=mean: each trajectory weighted by
# J - mean_Omega J) at a constant Adam 3e-5 instead of 1e-4 then 3e-5 after 12. docs/experiments.md, "The ES baseline
# at Adam 3e-5 from the start"; the same baseline at 1e-4 then 3e-5 overshot on seed 9 (docs/experiments.md, "The ES
# baseline on J"). Measured (one run per training seed, fresh evaluation, n = 1,000, as trained): the last
# policy after 20 >= 0.95 on 12 of 12 seeds (0.957-0.990, seeds 0-11); 57-100 min of training on one core
# here; 8 more updates changed it by +1.3 / -0.8 points (docs/experiments.md, "Eight more updates, a fifth seed").
defaults:
  - long
  - _self_
oes:
  lr: 3.0e-5
  lr_schedule: constant
  lr_milestones: []
  feedback_baseline: mean
