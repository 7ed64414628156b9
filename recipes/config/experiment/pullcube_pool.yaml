# @package _global_
# python recipes/oes_maniskill.py +experiment=pullcube_pool : Online-ES on the PullCube-v1 50-scene pool in two
# updates of |Omega| = 2,500 (Adam 1e-4, no step check): the first at sigma = 0.02, the second at 0.01, each
# Omega from the current policy's own episodes (oes.max_staleness=0; the default 1 lets the SFT policy's
# left-over failures fill half of update 2's failure slots and the run ends at 0.860). docs/experiments.md,
# "PullCube-v1 on the pool: a second step at sigma = 0.01 adds" and "PullCube-v1 on the pool, two updates: three
# training seeds". Measured (one run per training seed, oes.seed=0/1/2, fresh evaluation, n = 1,000 paired
# episodes, as trained): SFT 0.716 -> 0.972 / 0.982 / 0.981 (after update 1: 0.902 / 0.906 / 0.941). 31-77 min of
# training on one core here (the longer runs two at a time on a slower machine), plus the recipe's 400-episode
# evaluation. The SFT baseline is not evaluated (eval.baseline=false, as measured): add eval.baseline=true to
# evaluate it beside the adapted policy (400 more episodes).
sft:
  env:
    env_id: PullCube-v1
env:
  parallel: false
  scenes:
    mode: pool
oes:
  omega_size: 2500
  max_episodes_without_fill: 12000
  num_updates: 2
  sigma_end: 0.01
  anneal_updates: 1
  max_staleness: 0
  actor_checkpoints: [1]
  step_check:
    z: null
eval:
  every: 0
  clip_actions: true
  baseline: false
