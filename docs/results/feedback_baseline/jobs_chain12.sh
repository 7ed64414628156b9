#!/bin/bash
# chain12.sh: seed 9 (this install), a new 20-update run with the ES baseline (as chain10.sh + oes.feedback_baseline=mean)
cd /work/main && source .venv/bin/activate && export OMP_NUM_THREADS=1
# (started beside chain11.sh A and B; first written to wait for chain11_A.done)
E=/work/runs/eval; R=/work/runs/base_s9; rm -rf $R
ev() { python -m torchrl_oes.evaluation --checkpoint $1 --episodes 1000 --scenes fixed --seed 456 --num-envs 1 --json $2 > $2.log 2>&1; }
python recipes/oes_maniskill.py eval.clip_actions=false oes.seed=9 oes.num_updates=20 eval.every=0 eval.baseline=false eval.final_episodes=0 env.parallel=false run_dir=$R logger.progress=false oes.lr_schedule=step 'oes.lr_milestones=[12]' 'oes.actor_checkpoints=[12,16]' oes.keep_best=true oes.step_check.final=true oes.feedback_baseline=mean > $R.log 2>&1
ev $R/oes_actor.pt $E/base_s9_20.json
ev $R/oes_actor_best.pt $E/base_s9_best.json
echo done > /work/runs/chain12.done
