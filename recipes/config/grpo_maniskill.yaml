# GRPO on ManiSkill: the critic-free RL baseline of Online-ES, on the SAME flow policy and SFT checkpoint.
#
#   python recipes/grpo_maniskill.py                             # the embedded default (CPU)
#   python recipes/grpo_maniskill.py grpo.iterations=100 grpo.group_size=16
#   python recipes/grpo_maniskill.py env.scenes.mode=pool        # groups on the 50-scene pool's scenes
#
# Pipeline: SFT baseline (cached) -> FlowSDEActor on its weights -> per iteration,
# groups_per_iteration groups of group_size episodes, each group on one scene (the env's scene
# schedule resets G consecutive episodes to the same scene) -> episode return -> advantage
# normalized within the group (mean 0, std 1), broadcast to the episode's chunks -> ClipPPOLoss
# (TorchRL's, no critic, the precomputed "advantage") -> evaluation as in Online-ES.

defaults:
  - sft_maniskill@sft          # the SFT baseline's config, under `sft`
  - _self_

env:
  num_envs: 2                  # rollout envs (CPU sim: one worker process each; GPU: one batched env)
  parallel: true               # ParallelEnv (true) or SerialEnv (false) on the CPU sim
  sim_backend: ${sft.env.sim_backend}   # cpu or physx_cuda: set env.sim_backend=physx_cuda (the SFT step stays on cpu)
  max_episode_steps: ${sft.env.max_episode_steps}  # horizon (env steps); episodes end at first success
  reward_mode: sparse          # sparse (1 at success, the signal Online-ES gets), dense or normalized_dense
  scenes:                      # the training / evaluation scenes (as in oes_maniskill.yaml); GRPO
                               # trains on groups of the same scenes (pool: in a shuffled cycle)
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

grpo:
  iterations: 40               # collection + update rounds
  group_size: 8                # G, episodes per scene group
  groups_per_iteration: 2      # groups (scenes) per iteration; G * groups must be a multiple of env.num_envs
  epochs: 2                    # passes over each iteration's chunks
  minibatch_size: 64           # chunks per gradient step
  clip_epsilon: 0.2            # ratio clip
  entropy_coeff: 0.0           # entropy bonus (only matters with sde.learn_sigma)
  adv_eps: 1.0e-6              # std floor of the group normalization; all-equal groups get advantage 0
  actor_lr: 1.0e-6             # Adam lr of the velocity net (and log sigma). Measured at sigma=0.1, 8 steps:
                               # 1e-6 -> KL 0.02 (19% clipped), 3e-6 -> 0.08 (66%), 1e-5 -> 0.37 (92%)
  target_kl: 0.05              # stop the iteration's epochs at the first minibatch whose kl_approx exceeds this (not stepped on); null: never
  grad_clip: 1.0               # max gradient norm; null disables
  max_chunks: null             # stop once this many chunk steps were collected (an env-step budget); null: iterations only
  seed: 0                      # seeds the policy's noise, the envs and the group scene order

eval:
  every: 10                    # evaluate adapted + baseline every this many iterations (0: only before/after)
  every_chunks: null           # evaluate each time this many more chunk steps were collected (overrides every)
  episodes: 40                 # episodes per point of the curve
  final_episodes: 200          # episodes of the final before/after evaluation (per policy)
  num_envs: 2                  # evaluation envs
  seed: 123                    # evaluation seed (same for adapted and baseline, and as Online-ES)
  policy: ode                  # evaluate the deterministic flow (ode, as Online-ES) or the SDE sampler (sde)
  clip_actions: false          # true: run the chunks clipped to [-1, 1] (normalized), as Online-ES evaluates; false: as trained

logger:
  backend: csv                 # TorchRL logger: csv, tensorboard, wandb, mlflow or none
  exp_name: grpo_maniskill     # experiment name
  progress: true               # tqdm bars

run_dir: null                  # null = Hydra's run dir
