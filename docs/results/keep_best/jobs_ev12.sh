#!/bin/bash
# ev12.sh : after chain6 on seed 13 (one core free), the fresh evaluation of the policy kept after 12 updates
# (oes.actor_checkpoints) of seeds 10, 11, 13, then 12 once its chain is done
cd /work/main && source .venv/bin/activate && export OMP_NUM_THREADS=1
E=/work/runs/eval
ev() { python -m torchrl_oes.evaluation --checkpoint $1 --episodes 1000 --scenes fixed --seed 456 --num-envs 1 --json $2 > $2.log 2>&1; }
while [ ! -f /work/runs/chain6_13.done ]; do sleep 10; done
for S in 10 11 13; do ev /work/runs/best_s$S/oes_actor_12.pt $E/best_s${S}_12.json; done
while [ ! -f /work/runs/chain6_12.done ]; do sleep 10; done
ev /work/runs/best_s12/oes_actor_12.pt $E/best_s12_12.json
echo done > /work/runs/ev12.done
