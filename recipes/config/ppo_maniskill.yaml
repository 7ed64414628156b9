# PPO on ManiSkill: the RL baseline of Online-ES, on the SAME flow policy and SFT checkpoint.
#
#   python recipes/ppo_maniskill.py                              # the embedded default (CPU)
#   python recipes/ppo_maniskill.py ppo.iterations=200 eval.final_episodes=400
#   python recipes/ppo_maniskill.py env.reward_mode=normalized_dense   # shaped reward instead
#   python recipes/ppo_maniskill.py env.scenes.mode=pool         # 50-scene pool
#
# Pipeline: SFT baseline (cached, `sft` = recipes/config/sft_maniskill.yaml) -> FlowSDEActor on
# its weights (Gaussian transitions per Euler step: a log-likelihood for the chunk) -> Collector
# over the chunked env (one env step = one chunk) -> GAE over chunks with a critic V(o) ->
# ClipPPOLoss (TorchRL's, unchanged) -> evaluation of the deterministic flow policy with the
# fine-tuned weights and of the SFT baseline at the same points and seeds -> table, curve, logs.

defaults:
  - sft_maniskill@sft          # the SFT baseline's config, under `sft`
  - _self_

env:
  num_envs: 2                  # rollout envs (CPU sim: one worker process each; GPU: one batched env)
  parallel: true               # ParallelEnv (true) or SerialEnv (false) on the CPU sim
  sim_backend: ${sft.env.sim_backend}   # cpu or physx_cuda: set env.sim_backend=physx_cuda (the SFT step stays on cpu)
  max_episode_steps: ${sft.env.max_episode_steps}  # horizon (env steps); episodes end at first success
  reward_mode: sparse          # sparse (1 at success, the signal Online-ES gets), dense or normalized_dense
  scenes:                      # the training / evaluation scenes (as in oes_maniskill.yaml)
    mode: fixed                # fixed (one scene), pool (num_scenes scenes) or random
    seed: ${sft.eval.fixed_scene_seed}  # the fixed scene / first pool seed (not a demo scene)
    num_scenes: 50             # pool size (mode=pool)
    order: random              # pool order: random or cycle

sde:                           # the stochastic denoising chain (torchrl_oes.modules.FlowSDEActor)
  sigma: 0.1                   # per-step noise std sigma_k (normalized action units); one value or K values.
                               # Measured on the SFT policy: the executed chunk moves ~1.2 sigma rms from the ODE
                               # chunk of the same z (0.05 -> 0.06, the scale of Online-ES's sigma=0.05); but at
                               # 0.05 the chain log-prob (K*H*A = 320 dims) is so sharp that one Adam step at
                               # lr 1e-5 gives KL 0.5 / 67% clipped; KL scales ~ 1/sigma^2, hence 0.1
  learn_sigma: false           # Flow-Noise: learn log sigma_k (a [K] parameter) instead of fixing it
  sigma_min: 1.0e-3            # clamp of a learned sigma
  sigma_max: 0.5
  include_prior: false         # add log N(z; 0, I) to the log-prob (a constant: ratios are unchanged)

ppo:
  iterations: 60               # collection + update rounds
  chunks_per_iteration: 128    # chunk steps collected per iteration (all envs together)
  epochs: 4                    # passes over each batch
  minibatch_size: 64           # chunks per gradient step
  gamma: 0.99                  # discount per chunk (one env step = one chunk of H actions)
  lmbda: 0.95                  # GAE lambda
  clip_epsilon: 0.2            # PPO ratio clip
  normalize_advantage: true    # standardize advantages per minibatch (ClipPPOLoss option)
  entropy_coeff: 0.0           # entropy bonus (only matters with sde.learn_sigma; the fixed-sigma entropy is a constant)
  critic_coeff: 1.0            # weight of the critic loss
  loss_critic_type: l2         # l2, l1 or smooth_l1
  critic_hidden: 256           # critic MLP width
  critic_depth: 2              # critic MLP hidden layers
  actor_lr: 1.0e-6             # Adam lr of the velocity net (and log sigma). Measured at sigma=0.1, 8 steps:
                               # 1e-6 -> KL 0.02 (19% clipped), 3e-6 -> 0.08 (66%), 1e-5 -> 0.37 (92%)
  target_kl: 0.05              # stop the iteration's epochs at the first minibatch whose kl_approx exceeds this (not stepped on); null: never
  critic_lr: 1.0e-3            # Adam lr of the critic
  grad_clip: 1.0               # max gradient norm (policy and critic together); null disables
  max_chunks: null             # stop once this many chunk steps were collected (an env-step budget); null: iterations only
  seed: 0                      # seeds the policy's noise and the envs

eval:
  every: 20                    # evaluate adapted + baseline every this many iterations (0: only before/after)
  every_chunks: null           # evaluate each time this many more chunk steps were collected (overrides every)
  episodes: 40                 # episodes per point of the curve
  final_episodes: 200          # episodes of the final before/after evaluation (per policy)
  num_envs: 2                  # evaluation envs
  seed: 123                    # evaluation seed (same for adapted and baseline, and as Online-ES)
  policy: ode                  # evaluate the deterministic flow (ode, as Online-ES) or the SDE sampler (sde)
  clip_actions: false          # true: run the chunks clipped to [-1, 1] (normalized), as Online-ES evaluates; false: as trained

logger:
  backend: csv                 # TorchRL logger: csv, tensorboard, wandb, mlflow or none
  exp_name: ppo_maniskill      # experiment name
  progress: true               # tqdm bars

run_dir: null                  # null = Hydra's run dir
