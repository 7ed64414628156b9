#!/bin/bash
# chain7.sh TAG SEED... : as chain6.sh (20 updates, 1e-4 then 3e-5 after 12, keep_best, step_check.final)
# with oes.step_check.reference=best: every step is judged against the best online rate so far,
# not only the last accepted one; fresh eval of the kept best and the last policy
cd /work/main && source .venv/bin/activate && export OMP_NUM_THREADS=1
E=/work/runs/eval; mkdir -p $E
ev() { python -m torchrl_oes.evaluation --checkpoint $1 --episodes 1000 --scenes fixed --seed 456 --num-envs 1 --json $2 > $2.log 2>&1; }
TAG=$1; shift
for S in "$@"; do
  R=/work/runs/${TAG}_s$S; rm -rf $R
  python recipes/oes_maniskill.py eval.clip_actions=false oes.seed=$S oes.num_updates=20 eval.every=0 eval.baseline=false eval.final_episodes=0 env.parallel=false run_dir=$R logger.progress=false oes.lr_schedule=step 'oes.lr_milestones=[12]' 'oes.actor_checkpoints=[12,16]' oes.keep_best=true oes.step_check.final=true oes.step_check.reference=best > /work/runs/${TAG}_s$S.log 2>&1
  ev $R/oes_actor_best.pt $E/${TAG}_s${S}_best.json
  ev $R/oes_actor.pt $E/${TAG}_s${S}_20.json
  echo done > /work/runs/chain7_${TAG}_$S.done
done
