#!/bin/bash
# job.sh NAME EXTRA...: the main command with env.num_envs=8 (SerialEnv, one core), training only; then the fresh eval.
N=$1; shift
cd /work/main && source .venv/bin/activate && export OMP_NUM_THREADS=1
R=/work/runs/ne8/$N; rm -rf $R
python recipes/oes_maniskill.py env.num_envs=8 env.parallel=false eval.every=0 eval.final_episodes=0 eval.baseline=false logger.progress=false run_dir=$R "$@" > $R.log 2>&1
echo trained > /work/runs/ne8/$N.trained
python -m torchrl_oes.evaluation --checkpoint $R/oes_actor.pt --episodes 1000 --scenes fixed --seed 456 --num-envs 1 --json /work/runs/ne8/${N}_fresh.json > /work/runs/ne8/${N}_eval.log 2>&1
echo done > /work/runs/ne8/$N.done
