#!/bin/bash
# lc20.sh S: the one-flag recipe +experiment=long_centered (recipe evaluations off), training seed S; then
# fresh evals (seed 456, n=1000, as trained) of the last policy and the kept one.
S=$1
cd /work/main && source .venv/bin/activate && export OMP_NUM_THREADS=1
E=/work/runs/eval; R=/work/runs/lc20_s$S; rm -rf $R; mkdir -p $E
ev() { python -m torchrl_oes.evaluation --checkpoint $1 --episodes 1000 --scenes fixed --seed 456 --num-envs 1 --json $2 > $2.log 2>&1; }
python recipes/oes_maniskill.py +experiment=long_centered oes.seed=$S eval.every=0 eval.baseline=false eval.final_episodes=0 env.parallel=false run_dir=$R logger.progress=false > $R.log 2>&1
echo trained > /work/runs/lc20_$S.trained
ev $R/oes_actor.pt $E/lc20_s${S}_last.json
if ! cmp -s $R/oes_actor.pt $R/oes_actor_best.pt; then ev $R/oes_actor_best.pt $E/lc20_s${S}_best.json; fi
echo done > /work/runs/lc20_$S.done
