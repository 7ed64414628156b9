#!/bin/bash
# chain3.sh SEED ARM : resume a 3e-5 arm from 16 to 20 (same settings, moments kept), evaluate
cd /work/main && source .venv/bin/activate && export OMP_NUM_THREADS=1
S=$1; V=$2; R=/work/runs/s${S}_$V; E=/work/runs/eval
python recipes/oes_maniskill.py eval.clip_actions=false oes.seed=$S oes.num_updates=20 oes.lr=3e-5 eval.every=0 eval.baseline=false eval.final_episodes=0 env.parallel=false run_dir=$R logger.progress=false oes.resume=true > $R/run20.log 2>&1
cp $R/oes_actor.pt $R/actor20.pt; cp $R/summary.json $R/summary20.json
python -m torchrl_oes.evaluation --checkpoint $R/actor20.pt --episodes 1000 --scenes fixed --seed 456 --num-envs 1 --json $E/s${S}_${V}_20.json > $E/s${S}_${V}_20.log 2>&1
echo done > /work/runs/chain3_${S}_$V.done
