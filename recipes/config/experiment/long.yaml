# @package _global_
# python recipes/oes_maniskill.py +experiment=long : the 20-update recipe of docs/experiments.md ("Keeping the run's
# best policy by its online success: oes.keep_best"), as one flag on top of the embedded default.
# Adam 1e-4 for 12 updates, then 3e-5 (torch's MultiStepLR); every step judged, the last one too; the
# policy with the best online success kept as run_dir/oes_actor_best.pt and evaluated beside the last
# one at the end, on the same episodes. Measured (one run per training seed, fresh evaluation):
# the kept policy >= 0.95 on 5 of 6 seeds. Add oes.step_check.reference=best to judge every step
# against the best rate so far (docs/experiments.md, "The step check against the best rate": 3 of 4 seeds).
# 35-106 min of training on one core here (PushCube-v1, fixed scene; the measured runs' summary.json
# time.train_s, the longer ones with other jobs beside them), plus the evaluations.
oes:
  num_updates: 20
  lr_schedule: step
  lr_milestones: [12]
  keep_best: true
  actor_checkpoints: [12, 16]
  step_check:
    final: true
eval:
  every: 4
