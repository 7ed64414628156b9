#!/bin/bash
# job.sh S: +experiment=long_centered oes.in_flight_only=true, training seed S, training only; then the fresh eval of the last policy.
S=$1
cd /work/main && source .venv/bin/activate && export OMP_NUM_THREADS=1
R=/work/runs/lcf/s$S; rm -rf $R
python recipes/oes_maniskill.py +experiment=long_centered oes.in_flight_only=true oes.seed=$S eval.every=0 eval.baseline=false eval.final_episodes=0 env.parallel=false run_dir=$R logger.progress=false > $R.log 2>&1
echo trained > /work/runs/lcf/s$S.trained
python -m torchrl_oes.evaluation --checkpoint $R/oes_actor.pt --episodes 1000 --scenes fixed --seed 456 --num-envs 1 --json /work/runs/lcf/s${S}_last.json > /work/runs/lcf/s${S}_eval.log 2>&1
echo done > /work/runs/lcf/s$S.done
