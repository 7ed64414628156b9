#!/bin/bash
# ev16.sh SEED : after chain5, the fresh evaluation of the policy kept after 16 updates
cd /work/main && source .venv/bin/activate && export OMP_NUM_THREADS=1
S=$1; E=/work/runs/eval
while [ ! -f /work/runs/chain5_$S.done ]; do sleep 10; done
python -m torchrl_oes.evaluation --checkpoint /work/runs/step_s$S/oes_actor_16.pt --episodes 1000 --scenes fixed --seed 456 --num-envs 1 --json $E/step_s${S}_16.json > $E/step_s${S}_16.json.log 2>&1
echo done > /work/runs/ev16_$S.done
