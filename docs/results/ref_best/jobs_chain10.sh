#!/bin/bash
# chain10.sh TAG SEED... : chain7.sh with the default last-point reference (same-install control for seeds 9, 11)
cd /work/main && source .venv/bin/activate && export OMP_NUM_THREADS=1
E=/work/runs/eval; mkdir -p $E
ev() { python -m torchrl_oes.evaluation --checkpoint $1 --episodes 1000 --scenes fixed --seed 456 --num-envs 1 --json $2 > $2.log 2>&1; }
TAG=$1; shift
for S in "$@"; do
  R=/work/runs/${TAG}_s$S; rm -rf $R
  python recipes/oes_maniskill.py eval.clip_actions=false oes.seed=$S oes.num_updates=20 eval.every=0 eval.baseline=false eval.final_episodes=0 env.parallel=false run_dir=$R logger.progress=false oes.lr_schedule=step 'oes.lr_milestones=[12]' 'oes.actor_checkpoints=[12,16]' oes.keep_best=true oes.step_check.final=true > /work/runs/${TAG}_s$S.log 2>&1
  ev $R/oes_actor_best.pt $E/${TAG}_s${S}_best.json
  ev $R/oes_actor.pt $E/${TAG}_s${S}_20.json
  echo done > /work/runs/chain10_${TAG}_$S.done
done
