#!/bin/bash
# chain6.sh SEED... : for each seed in turn, one run of 20 updates with the step schedule
# (1e-4 for 12 updates, then 3e-5), oes.keep_best=true and oes.step_check.final=true (the last
# policy judged too, so keep_best considers it); fresh eval of the kept best and of the last policy
cd /work/main && source .venv/bin/activate && export OMP_NUM_THREADS=1
E=/work/runs/eval; mkdir -p $E
ev() { python -m torchrl_oes.evaluation --checkpoint $1 --episodes 1000 --scenes fixed --seed 456 --num-envs 1 --json $2 > $2.log 2>&1; }
for S in "$@"; do
  R=/work/runs/best_s$S; rm -rf $R
  python recipes/oes_maniskill.py eval.clip_actions=false oes.seed=$S oes.num_updates=20 eval.every=0 eval.baseline=false eval.final_episodes=0 env.parallel=false run_dir=$R logger.progress=false oes.lr_schedule=step 'oes.lr_milestones=[12]' 'oes.actor_checkpoints=[12,16]' oes.keep_best=true oes.step_check.final=true > /work/runs/best_s$S.log 2>&1
  ev $R/oes_actor_best.pt $E/best_s${S}_best.json
  ev $R/oes_actor.pt $E/best_s${S}_20.json
  echo done > /work/runs/chain6_$S.done
done
