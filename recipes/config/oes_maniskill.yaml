# Online-ES on ManiSkill: the project's main job.
#
#   python recipes/oes_maniskill.py                       # the embedded default (CPU, ~17 min on 2 cores)
#   python recipes/oes_maniskill.py run_dir=R oes.resume=true oes.num_updates=12  # 8 more updates on run R:
#                                                       # fresh-seed >= 0.95: 3 of 8 training seeds as trained,
#                                                       # 6 of 8 unclipped (docs/experiments.md)
#   python recipes/oes_maniskill.py oes.num_updates=20 oes.lr_schedule=step 'oes.lr_milestones=[12]' \
#       oes.keep_best=true oes.step_check.final=true     # 20 updates, 1e-4 then 3e-5, the best policy kept:
#                                                       # R/oes_actor_best.pt >= 0.95 afresh on 5 of 6 seeds
#                                                       # (35-46 min a run on one core, its evaluations off:
#                                                       # docs/results/keep_best/command.txt)
#   python recipes/oes_maniskill.py +experiment=long     # the same as one flag, with the curve every 4 updates
#                                                       # and the kept policy evaluated beside the last one
#                                                       # (recipes/config/experiment/long.yaml)
#   python recipes/oes_maniskill.py +experiment=long_centered  # 20 updates with the ES baseline on J at a constant
#                                                       # Adam 3e-5 (recipes/config/experiment/long_centered.yaml;
#                                                       # docs/experiments.md "The ES baseline at Adam 3e-5 from the start":
#                                                       # >= 0.95 afresh on 12 of 12 seeds, 57-100 min a run)
#   python recipes/oes_maniskill.py env.scenes.mode=pool  # 50-scene pool instead of a fixed scene
#   python recipes/oes_maniskill.py env.scenes.mode=pool oes.omega_size=2500 oes.max_episodes_without_fill=8000 \
#       eval.every=0 env.parallel=false oes.step_check.z=null eval.clip_actions=false  # the pool at Adam 1e-4
#       (0.614 -> 0.863 unclipped, 54 min; pinned install: 0.581 -> 0.842 / 0.832 / 0.807, seeds 0-2, control 0.295)
#
# Pipeline: demos -> SFT baseline (cached, the `sft` section is recipes/config/sft_maniskill.yaml)
# -> Online-ES (perturbed rollouts, Omega with |S| > 2|F|, OnlineESLoss, one optimizer step per
# Omega) -> evaluation of the adapted policy and, at the same points and seeds, of the SFT
# baseline (the no-update control) -> table, PNG curve, TorchRL logger output.

defaults:
  - sft_maniskill@sft          # the SFT baseline's config, under `sft` (override e.g. sft.train.steps=2000)
  - _self_

sft:
  eval:                        # this recipe evaluates the SFT baseline itself (eval.* below), so the SFT
    every: 0                   # step's own evaluations are skipped here (~2 min on a fresh checkout); they
    final_episodes: 0          # are not part of the SFT cache key, so the checkpoint is the same one

env:
  num_envs: 2                  # rollout envs (CPU sim: one worker process each; GPU: one batched env)
  parallel: true               # ParallelEnv (true) or SerialEnv (false) on the CPU sim
  sim_backend: ${sft.env.sim_backend}   # cpu or physx_cuda: set env.sim_backend=physx_cuda (the SFT step stays on cpu)
  max_episode_steps: ${sft.env.max_episode_steps}  # horizon (env steps); episodes end at first success
  scenes:                      # the adaptation scenes (see torchrl_oes.envs.SceneConfig)
    mode: fixed                # fixed (one scene), pool (num_scenes scenes) or random
    seed: ${sft.eval.fixed_scene_seed}  # the fixed scene / first pool seed (not a demo scene)
    num_scenes: 50             # pool size (mode=pool)
    order: random              # pool order: random or cycle

oes:
  # The default is the large-|Omega| setting that measurably learns here (docs/experiments.md, "Results on the
  # fixed scene"): with |Omega| = 10 an update's ES direction is almost pure noise (cosine <= 0.07
  # with the ES gradient, benchmarks/es_signal.py); 400 trajectories per update make it ~0.5
  # (3,000-trajectory measurement; the 50-scene pool's signal is ~6x weaker).
  # The paper's small-|Omega| setting: oes.omega_size=10 oes.num_updates=60 oes.sigma=0.05
  # oes.lr=1e-6 oes.target=executed (torchrl_oes.online_es.SMALL_OMEGA_OVERRIDES, the ablations').
  num_updates: 4               # optimizer updates (one per Omega): 0.620 -> 0.845 after 4 (n = 400,
                               # evaluated as trained; unclipped 0.632 -> 0.870, and 0.928 after 8)
  max_chunks: null             # optional budget of collected chunks (env steps of the chunked env); null = none
  omega_size: 400              # |Omega|, trajectories per update (the paper: 10)
  success_fraction: 0.8        # target S share of Omega (8:2); |S| > 2|F| always holds
  feedback: failure_aware      # failure_aware (J = +1/-1) or success_only (J = 1/0)
  feedback_baseline: null      # null (J as given, the paper) or mean: weight each trajectory by J - mean_Omega(J),
                               # the ES baseline (same direction in expectation, less variance when Omega is
                               # mostly successes); may change on resume. One run each (docs/experiments.md, "The ES
                               # baseline on J"): seed 11 kept 0.990 after 9 updates (plain 0.933), seed 9
                               # 0.850 (plain 0.962); resumed 20 -> 28 at 3e-5: 0.958 (0.932) and 0.953 (0.960)
  success: once                # what counts as a success for J: once (solved at some step; episodes end
                               # there) or at_end (solved when the horizon ends; episodes run to it, so J
                               # also rewards holding the goal: success_at_end falls for fast runs with once)
  max_staleness: 1             # drop trajectories older than this many updates (0 = strictly on-policy). 1 also
                               # keeps the previous policy's left-over failures for the next Omega: 230-270 of 500 in
                               # update 2 on the PullCube-v1 pool (docs/experiments.md, "a second step at sigma = 0.01")
  in_flight_only: false        # true: of the trajectories with older chunks, keep only those still running at the
                               # update (drops the previous policy's left-overs, keeps its episodes in flight).
                               # Here: success_once no lower, success_at_end 0.658 / 0.646 / 0.812 / 0.391 -> 0.874 /
                               # 0.823 / 0.853 / 0.513 (seeds 0-2, 4; seed 3 unchanged; fresh; docs/experiments.md
                               # "Dropping the previous policy's left-overs"); on +experiment=long_centered (seeds
                               # 0, 3) success_once 0.980 / 0.963, success_at_end 0.643 -> 0.705, 0.912 -> 0.918;
                               # with env.num_envs=8 (seeds 0-4) success_at_end higher on 5 of 5, success_once
                               # higher on 3 (0.767 -> 0.846, 0.834 -> 0.866, 0.855 -> 0.919) and lower on seeds 1
                               # and 4 (0.917 -> 0.876, 0.941 -> 0.912) ("Eight rollout envs")
  judge_window: finished       # which finished episodes measure a policy for step_check, keep_best, the plateau and
                               # failure_rate lrs: finished (all since the last Omega, the episodes in flight at the
                               # update included: with 2 envs at most 2 of ~430) or cohort (those begun after the update
                               # up to the moment Omega could fill, judged once all have finished: unbiased when Omega
                               # fills within a horizon, as on the GPU sim with many envs; waits up to one horizon)
  max_episodes_without_fill: 3000  # stop with an error if Omega cannot fill after this many episodes
  sigma: 0.02                  # perturbation std in normalized action units (constant); 18% of mirrored
                               # pairs disagree at 0.02: the outcome still varies smoothly with eps
  sigma_end: null              # set to anneal linearly from sigma to sigma_end over anneal_updates
  anneal_updates: 2500         # length of the linear anneal (paper: 0.3 -> 0.03 over 2,500 updates)
  sigma_steps: null            # or a list: the sigma of updates 2, 3, ... in turn after oes.sigma (update 1), the
                               # last one held, e.g. oes.sigma=0.02 'oes.sigma_steps=[0.01,0.005]' (not with sigma_end)
  noise: iid                   # iid or smooth (temporally correlated along the chunk)
  smoothing: null              # null, poly or spline: refit the perturbed chunk (real robots)
  mirrored: false              # antithetic pairs (+eps / -eps on env pairs sharing scene and z)
  target: perturbed            # the chunk the loss regresses onto: perturbed (tau + eps: tau_hat - tau
                               # = eps exactly, the ES estimator) or executed (clip(refit(tau + eps)):
                               # adds a clipping pull that does not depend on the outcome)
  optimizer: adam              # adam or sgd
  lr: 1.0e-4                   # learning rate. Adam's steps are sign-like (their size does not follow the
                               # gradient's), so with 4-8 updates the lr sets how far the policy moves
                               # (numbers below: unclipped evaluation, eval.clip_actions=false):
                               # 1e-5 (the default until 2026-12-14) gains 0.632 -> 0.760 in 4 updates,
                               # 1e-4 0.632 -> 0.870, 3e-4 overshoots (0.782). Without step_check, 1e-4
                               # is seed-fragile (oes.seed=1: 0.623 after 4); with it, 0.70-0.94 after 4
                               # over seeds 0-4, 7, and 6 of 8 seeds >= 0.95 (fresh eval) within 12
                               # updates. Its outcome-blind control collapses (0.307; 0.41 with the
                               # check); on the pinned install, with the check, it ends at 0.72 / 0.49 /
                               # 0.68 afresh over seeds 0-2 (SFT 0.644; Online-ES 0.945 / 0.850 on
                               # seeds 0 / 1). At |Omega| = 10 use ~1e-6 (SMALL_OMEGA_OVERRIDES)
  lr_schedule: constant        # constant, cosine (decays oes.lr to 0 over oes.num_updates), failure_rate
                               # (each step's lr = oes.lr * min(1, f / f_first): f the online failure rate of
                               # the episodes it is computed from, f_first the first Omega's; the step
                               # shrinks as the policy converges; docs/experiments.md, "A step that shrinks") or step
                               # (torch's MultiStepLR: oes.lr times oes.lr_gamma after each of oes.lr_milestones
                               # updates; e.g. oes.lr_milestones=[12]: 1e-4 for 12 updates, then 3e-5) or
                               # plateau (torchrl_oes.online_es.PlateauRestart: after oes.lr_patience judged
                               # policies without a new best online success, the lr times oes.lr_gamma,
                               # from the best policy's weights; seed 10: held at its best, not lifted)
  lr_milestones: []            # oes.lr_schedule=step: update counts after which the lr is multiplied by lr_gamma
  lr_gamma: 0.3                # oes.lr_schedule=step / plateau: the factor (1e-4 * 0.3 = 3e-5)
  lr_patience: 3               # oes.lr_schedule=plateau: judged policies (rejected steps included) in a row
                               # that do not beat the best online success, before the lr is lowered
  lr_restore_best: true        # oes.lr_schedule=plateau: go back to the best policy's weights when it is
                               # (its Omega's episodes are discarded: one more Omega of collection)
  grad_clip: null              # max gradient norm; null disables
  step_check:                  # backtracking on the online success (torchrl_oes.online_es.SuccessStepCheck):
    z: 2.0                     # reject a step when the next Omega's online success is more than z standard
                               # errors below the one it was computed from; null = off. Costs no episodes
                               # unless it fires (then one Omega's collection); seed 1 at 1e-4: 0.623 -> 0.938
    shrink: 0.5                # a rejected step is retried at this fraction of its length
    max_retries: 2             # shrunk retries before going back to the last accepted weights
    final: false               # judge the last step too before the run ends (one more Omega of episodes;
                               # rejected -> shortened / reverted like any step): without it the final
                               # policy is the unjudged last step
    reference: last            # compare with the last accepted point (last) or the best rate so far (best;
                               # seed 4: rejected its drifting step, ended lower: 0.786 vs 0.819 fresh;
                               # with keep_best, 20 updates: seed 10 0.956 kept / 0.969 last vs 0.936 / 0.923,
                               # seed 8 0.962 / 0.980 vs 0.961 / 0.923 (one run each); seed 9 0.962 / 0.961,
                               # seed 11 0.933 / 0.933 (0.970 / 0.969 with last, on an earlier install):
                               # docs/experiments.md "The step check against the best rate", "... on two more seeds")
  seed: 0                      # seeds the perturbation, the policy's latent draws and the envs
  control: null                # random_outcome: a control run, not a method: outcomes replaced by
                               # coin flips at the running success rate (same S:F mix, no signal)
  actor_checkpoints: []        # update counts after which the policy is also saved as run_dir/oes_actor_{N}.pt
                               # (the oes_actor.pt format: torchrl_oes.evaluation --checkpoint reads it), e.g. [4,8]
  keep_best: false             # also keep the policy with the highest online success (its Omega's perturbed
                               # episodes; the SFT policy included) as run_dir/oes_actor_best.pt; the last
                               # policy is judged only with oes.step_check.final=true. Selected on the same
                               # episodes that rank it: evaluate it afresh. 20 updates, 1e-4 then 3e-5
                               # (oes.lr_schedule=step): kept policies >= 0.95 afresh on 5 of 6 seeds,
                               # last checkpoints on 4 of the same 6 (docs/experiments.md, "oes.keep_best on four more seeds")
  checkpoint_every: 1          # save the training state (policy, optimizer, sigma schedule, RNGs, curve)
                               # to run_dir/oes_state.pt every this many updates; 0 = never
  resume: false                # true: continue the run in run_dir from its oes_state.pt (error if absent);
                               # auto: resume if it is there, else start fresh (false in a run_dir that holds a run: refused). It may raise num_updates,
                               # change env.num_envs / eval.* but eval.seed / logger and oes.lr (not with the cosine / step schedules);
                               # the rest must match (checked first)
  resume_optimizer: true       # false: a resumed run starts Adam's moments and step count from zero (as a new run
                               # from the checkpoint would) while the lr, sigma, RNGs, sampler and check go on

eval:
  every: 2                     # evaluate adapted + baseline every this many updates (0: only before/after);
                               # the last update's point is the final evaluation
  every_chunks: null           # or evaluate after the update at which this many more chunk steps were collected
                               # (overrides every; the spacing of the PPO / GRPO recipes' curves: benchmarks/compare.py)
  episodes: 50                 # episodes per point of the curve
  final_episodes: 400          # episodes of the final before/after evaluation (per policy)
  num_envs: 2                  # evaluation envs
  seed: 123                    # evaluation seed (same for adapted and baseline at each point)
  baseline: true               # also evaluate the SFT baseline (no-update control) at each point
  reuse_baseline: true         # the frozen baseline's result depends only on (episodes, seed): run each
                               # count once and reuse it (false: evaluate it again at every point)
  clip_actions: true           # execute the evaluated chunks clipped to the perturbation's bounds ([-1, 1]
                               # normalized: the demos' range), as the rollout env executes clip(tau + eps);
                               # false: only the simulator's bounds, how the results before
                               # 2026-12-16 were measured (docs/experiments.md, "Evaluated as trained")

logger:
  backend: csv                 # TorchRL logger: csv, tensorboard, wandb, mlflow or none
  exp_name: oes_maniskill      # experiment name
  progress: true               # tqdm bars

tasks: null                    # a list of env ids (e.g. [PushCube-v1,PullCube-v1]): the whole job per task
                               # (own demos + SFT baseline each, same settings), one table + tasks.png;
                               # [PushCube-v1,PullCube-v1]: PullCube 0.735 -> 0.988 (n = 400), 56 min in all; seeds 1, 2 -> 0.998, 1.000
                               # (docs/experiments.md "Several tasks")
base_checkpoint: null          # a FlowMatchingActor checkpoint (.pt) to adapt instead of the SFT baseline:
                               # an earlier run's oes_actor.pt, an SFT checkpoint or your own flow policy. No demos
                               # or SFT are made; it is also the no-update control. Its extra must name sft.env's
                               # env_id and control_mode (checked before any env is made)
run_dir: null                  # null = Hydra's run dir
