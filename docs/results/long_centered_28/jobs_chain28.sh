#!/bin/bash
# chain28.sh S: +experiment=long_centered's flags spelled out (recipe evaluations off), 28 updates instead of 20,
# the policy also saved after 12, 16 and 20 (oes_actor_20.pt = what a 20-update run ends with: constant lr,
# nothing else depends on oes.num_updates except the final check); then fresh evals (seed 456, n=1000) of
# the policy after 20 and of the last one (after 28).
S=$1
cd /work/main && source .venv/bin/activate && export OMP_NUM_THREADS=1
E=/work/runs/eval; R=/work/runs/lc28_s$S; rm -rf $R; mkdir -p $E
ev() { python -m torchrl_oes.evaluation --checkpoint $1 --episodes 1000 --scenes fixed --seed 456 --num-envs 1 --json $2 > $2.log 2>&1; }
python recipes/oes_maniskill.py eval.clip_actions=false oes.seed=$S oes.num_updates=28 eval.every=0 eval.baseline=false eval.final_episodes=0 env.parallel=false run_dir=$R logger.progress=false oes.lr=3e-5 oes.lr_schedule=constant 'oes.actor_checkpoints=[12,16,20]' oes.keep_best=true oes.step_check.final=true oes.feedback_baseline=mean > $R.log 2>&1
echo trained > /work/runs/chain28_$S.trained
ev $R/oes_actor_20.pt $E/lc28_s${S}_20.json
ev $R/oes_actor.pt $E/lc28_s${S}_28.json
echo done > /work/runs/chain28_$S.done
