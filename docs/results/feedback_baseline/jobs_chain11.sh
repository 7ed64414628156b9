#!/bin/bash
# chain11.sh: seed 11 (this install) with the ES baseline (oes.feedback_baseline=mean).
#   A: resumed from the last-point run's 20-update state to 28 (as resume11.sh, plus the baseline)
#   B: a new 20-update run with the baseline from the start (as chain10.sh, plus the baseline)
cd /work/main && source .venv/bin/activate && export OMP_NUM_THREADS=1
E=/work/runs/eval; mkdir -p $E
ev() { python -m torchrl_oes.evaluation --checkpoint $1 --episodes 1000 --scenes fixed --seed 456 --num-envs 1 --json $2 > $2.log 2>&1; }
COMMON="eval.clip_actions=false oes.seed=11 eval.every=0 eval.baseline=false eval.final_episodes=0 env.parallel=false logger.progress=false oes.lr_schedule=step oes.lr_milestones=[12] oes.actor_checkpoints=[12,16] oes.keep_best=true oes.step_check.final=true oes.feedback_baseline=mean"
if [ "$1" = A ]; then
  R=/work/runs/base_s11_28; rm -rf $R; cp -r /work/runs/last_s11 $R
  python recipes/oes_maniskill.py $COMMON oes.num_updates=28 oes.resume=true run_dir=$R > $R.log 2>&1
  ev $R/oes_actor.pt $E/base_s11_28.json
  ev $R/oes_actor_best.pt $E/base_s11_28_best.json
else
  R=/work/runs/base_s11; rm -rf $R
  python recipes/oes_maniskill.py $COMMON oes.num_updates=20 run_dir=$R > $R.log 2>&1
  ev $R/oes_actor.pt $E/base_s11_20.json
  ev $R/oes_actor_best.pt $E/base_s11_best.json
fi
echo done > /work/runs/chain11_$1.done
