#!/bin/bash
# chain5.sh SEED WAITFOR : after WAITFOR exists, one run of 20 updates with the step schedule
# (1e-4 for 12 updates, then 3e-5), the policy kept after 12 and 16 and the best by online success;
# fresh eval after 12 and 20 and of the best
cd /work/main && source .venv/bin/activate && export OMP_NUM_THREADS=1
S=$1; R=/work/runs/step_s$S; E=/work/runs/eval; mkdir -p $E
while [ ! -f $2 ]; do sleep 20; done
ev() { python -m torchrl_oes.evaluation --checkpoint $1 --episodes 1000 --scenes fixed --seed 456 --num-envs 1 --json $2 > $2.log 2>&1; }
rm -rf $R
python recipes/oes_maniskill.py eval.clip_actions=false oes.seed=$S oes.num_updates=20 eval.every=0 eval.baseline=false eval.final_episodes=0 env.parallel=false run_dir=$R logger.progress=false oes.lr_schedule=step 'oes.lr_milestones=[12]' 'oes.actor_checkpoints=[12,16]' oes.keep_best=true > /work/runs/step_s$S.log 2>&1
ev $R/oes_actor_12.pt $E/step_s${S}_12.json
ev $R/oes_actor.pt $E/step_s${S}_20.json
ev $R/oes_actor_best.pt $E/step_s${S}_best.json
echo done > /work/runs/chain5_$S.done
