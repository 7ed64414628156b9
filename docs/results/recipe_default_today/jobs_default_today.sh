#!/bin/bash
# default_today.sh: the no-argument main command on this install (fresh run dir, SFT cache kept),
# then the fresh evaluation (seed 456, n=1000, as trained) of its adapted policy.
while [ ! -f /work/runs/lc20_3.done ]; do sleep 20; done
cd /work/main && source .venv/bin/activate && export OMP_NUM_THREADS=1
R=/work/runs/default_today; rm -rf $R
/usr/bin/time -v python recipes/oes_maniskill.py run_dir=$R logger.progress=false > $R.log 2>&1
python -m torchrl_oes.evaluation --checkpoint $R/oes_actor.pt --episodes 1000 --scenes fixed --seed 456 --num-envs 1 --json /work/runs/eval/default_today_fresh.json > /work/runs/eval/default_today_fresh.log 2>&1
echo done > /work/runs/default_today.done
