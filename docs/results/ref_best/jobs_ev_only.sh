#!/bin/bash
# ev_only.sh PID SEED: wait for run PID to end, then evaluate ref_sSEED's kept and last policies (fresh, seed 456)
cd /work/main && source .venv/bin/activate && export OMP_NUM_THREADS=1
E=/work/runs/eval; mkdir -p $E
ev() { python -m torchrl_oes.evaluation --checkpoint $1 --episodes 1000 --scenes fixed --seed 456 --num-envs 1 --json $2 > $2.log 2>&1; }
while kill -0 $1 2>/dev/null; do sleep 10; done
ev /work/runs/ref_s$2/oes_actor_best.pt $E/ref_s$2_best.json
ev /work/runs/ref_s$2/oes_actor.pt $E/ref_s$2_20.json
echo done > /work/runs/ev_only_$2.done
