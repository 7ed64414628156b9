#!/bin/bash
# chain8.sh WAITFILE SEED... : after WAITFILE exists, for each seed: 20 updates at Adam 1e-4 with
# oes.lr_schedule=plateau (lr x0.3 from the best policy's weights after 4 judged policies without
# a new best online success), keep_best, step_check.final; fresh eval of the kept best and the last policy
cd /work/main && source .venv/bin/activate && export OMP_NUM_THREADS=1
while [ ! -e "$1" ]; do sleep 20; done; shift
E=/work/runs/eval; mkdir -p $E
ev() { python -m torchrl_oes.evaluation --checkpoint $1 --episodes 1000 --scenes fixed --seed 456 --num-envs 1 --json $2 > $2.log 2>&1; }
for S in "$@"; do
  R=/work/runs/plat_s$S; rm -rf $R
  python recipes/oes_maniskill.py eval.clip_actions=false oes.seed=$S oes.num_updates=20 eval.every=0 eval.baseline=false eval.final_episodes=0 env.parallel=false run_dir=$R logger.progress=false oes.lr_schedule=plateau oes.lr_patience=4 'oes.actor_checkpoints=[12,16]' oes.keep_best=true oes.step_check.final=true > /work/runs/plat_s$S.log 2>&1
  ev $R/oes_actor_best.pt $E/plat_s${S}_best.json
  ev $R/oes_actor.pt $E/plat_s${S}_20.json
  echo done > /work/runs/chain8_$S.done
done
