#!/bin/bash
# regen.sh SEED : seeds 5-7 command of docs/experiments.md "Eight training seeds", to 12 updates
cd /work/main && source .venv/bin/activate && export OMP_NUM_THREADS=1
S=$1; R=/work/runs/s$S
python recipes/oes_maniskill.py eval.clip_actions=false oes.seed=$S oes.num_updates=12 eval.every=4 env.parallel=false run_dir=$R logger.progress=false > /work/runs/s$S.log 2>&1
