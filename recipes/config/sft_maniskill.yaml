# Supervised fine-tuning (flow-matching behaviour cloning) of an action-chunk policy on ManiSkill
# motion-planning demos: demos -> ActionChunkTransform targets -> FlowMatchingActor trained with
# FlowMatchingBCLoss (Adam) -> periodic + final evaluation -> checkpoint (run dir + shared cache).
#
#   python recipes/sft_maniskill.py                                  # the default baseline
#   python recipes/sft_maniskill.py train.steps=200 eval.final_episodes=20   # a quick run
#
# The default is a deliberately IMPERFECT baseline (the starting point Online-ES should improve):
# 20 demos, 2000 SFT steps, ~3 min on 2 shared CPU cores (of which ~2.5 min is the final
# evaluation). More data and more steps make it stronger, e.g.
#   python recipes/sft_maniskill.py demos.num_demos=40 train.steps=6000
#   python recipes/sft_maniskill.py demos.num_demos=100 train.steps=10000
# Measured (PushCube-v1, pd_ee_delta_pos, H=8, K=10, MLP 256x3, horizon 100, eval seed 0,
# success_once [95% Wilson]; fixed = scene seed 1000, random = fresh scenes):
#   demos  steps  lr      fixed                      random                     n/setting
#   20     1000   cosine  0.50 [0.40, 0.60]          0.49 [0.39, 0.59]          100
#   20     2000   cosine  0.675 [0.607, 0.736]       0.610 [0.541, 0.675]       200  <- default (2026-12-24,
#                         this install: docs/results/sft_default/; an earlier install gave 0.730 / 0.605)
#   20     2000   cosine  0.71 [0.62, 0.79]          0.61 [0.51, 0.70]          100  (train.seed=1)
#   20     3000   cosine  0.89 [0.81, 0.94]          0.67 [0.57, 0.75]          100
#   40     6000   cosine  0.89 [0.81, 0.94]          0.69 [0.59, 0.77]          100
#   100    10000  cosine  0.85 [0.77, 0.91]          0.69 [0.59, 0.77]          100
# On random scenes this setup plateaus near 0.7 with more demos/steps; the fixed scene gets to ~0.9.

# The trained checkpoint is also stored at a cache path keyed by the env/demos/policy/train
# sections (not eval/logger/cache): torchrl_oes.sft.load_or_train_sft(cfg) returns it without
# training when it exists (the Online-ES recipe uses this).

env:
  env_id: PushCube-v1          # ManiSkill task id (needs a motion-planning solver in torchrl_oes.demos)
  control_mode: pd_ee_delta_pos # controller of the demos and of the policy's actions
  obs_mode: state              # observation mode (flat state vector)
  sim_backend: cpu             # ManiSkill sim of the SFT evaluations: cpu (one env per process; the GPU sim is refused:
                               # the SFT policy trains on the CPU)
  max_episode_steps: 100       # evaluation horizon in env steps; PushCube demos are 61-78 steps

demos:
  num_demos: 20                # successful expert demos (motion planning, ~1.4 s each once, then cached)
  seed: 0                      # first scene seed of the demos (seeds seed, seed+1, ... are tried)
  cache_dir: null              # demo cache folder; null = $TORCHRL_OES_CACHE or ~/.cache/torchrl_oes/demos

policy:
  net: mlp                     # velocity network: mlp or dit
  chunk_size: 8                # H, actions per chunk (the env executes the whole chunk open loop)
  num_steps: 10                # K, Euler (or midpoint) integration steps of the flow
  integrator: euler            # euler or midpoint
  mlp:                         # MLPVelocityNet options (used when net=mlp)
    hidden: 256                # hidden width
    depth: 3                   # hidden layers
    time_embed_dim: 64         # sinusoidal time-embedding size
  dit:                         # DiTVelocityNet options (used when net=dit)
    width: 64                  # token width
    depth: 2                   # transformer blocks
    num_heads: 4               # attention heads (must divide width)
    time_embed_dim: 64         # sinusoidal time-embedding size
    mlp_ratio: 4               # block MLP width as a multiple of width

train:
  steps: 2000                  # gradient steps (Adam)
  batch_size: 256              # chunks per step, sampled uniformly from all demo steps
  lr: 3.0e-4                   # Adam learning rate (peak)
  lr_schedule: cosine          # cosine (decay to 0 over train.steps) or constant; with a constant
                               # rate the success rate swung 0.6 -> 0.9 -> 0.7 between 1k/2k/3k steps
  weight_decay: 0.0            # Adam weight decay
  grad_clip: 1.0               # max gradient norm; null disables clipping
  seed: 0                      # seeds initialization, minibatches and the flow-matching noise
  log_every: 50                # log loss/flow every this many steps

eval:
  every: 500                   # periodic evaluation every this many steps; 0 disables it
  episodes: 10                 # episodes per periodic evaluation (small: it is only a trend)
  scenes: random               # scenes of the periodic evaluation: fixed, pool or random
  final_episodes: 200          # episodes per final evaluation (per entry of final_scenes); 0 skips it
  final_scenes: [fixed, random] # final evaluations to run, each with final_episodes episodes
  fixed_scene_seed: 1000       # seed of the "fixed" scene (1000: not one of the demo scenes)
  pool_seed: 0                 # first seed of the "pool" scenes
  num_scenes: 50               # size of the "pool"
  seed: 0                      # evaluation seed (random-scene draws and the latent z)
  exploration: random          # random (sample z) or deterministic (z = 0)
  num_envs: 1                  # envs per evaluation batch (CPU sim: one sim per env)
  parallel: false              # ParallelEnv (true) or SerialEnv (false) for num_envs > 1; on 2 shared
                               # cores ParallelEnv was slower (0.60 vs 0.34 s/episode, 2 envs)
  progress: true               # tqdm bars for evaluation

logger:
  backend: csv                 # TorchRL logger: csv, tensorboard, wandb, mlflow, or none
  exp_name: sft_maniskill      # experiment name (folder of the CSV logs under the run dir)
  progress: true               # tqdm bar over training steps

cache:
  use: true                    # load_or_train_sft: reuse a cached checkpoint for this config
  dir: null                    # checkpoint cache; null = $TORCHRL_OES_SFT_CACHE or ~/.cache/torchrl_oes/sft

run_dir: null                  # where train_sft writes logs/checkpoint; null = Hydra's run dir
                               # (under the recipe) or ./outputs/sft_maniskill/<time> otherwise
