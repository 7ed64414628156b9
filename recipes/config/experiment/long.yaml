# @package _global_
# python recipes/oes_maniskill.py +experiment=long : the 20-update recipe of the README
# ("The step check against the best rate ..."), one flag on top of the embedded default.
# Adam 1e-4 for 12 updates, then 3e-5 (torch's MultiStepLR); every step judged, the last one too,
# against the best online success so far; the policy with the best online success kept as
# run_dir/oes_actor_best.pt and evaluated beside the last one at the end (same episodes).
# About 65 min of training on one core (PushCube-v1, fixed scene), plus the evaluations.
oes:
  num_updates: 20
  lr_schedule: step
  lr_milestones: [12]
  keep_best: true
  actor_checkpoints: [12, 16]
  step_check:
    final: true
    reference: best
eval:
  every: 4
