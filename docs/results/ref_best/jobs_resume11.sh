#!/bin/bash
# resume11.sh: seed 11 (last-point reference, this install) resumed from 20 to 28 updates, then fresh evals
cd /work/main && source .venv/bin/activate && export OMP_NUM_THREADS=1
E=/work/runs/eval; R=/work/runs/last_s11_28
ev() { python -m torchrl_oes.evaluation --checkpoint $1 --episodes 1000 --scenes fixed --seed 456 --num-envs 1 --json $2 > $2.log 2>&1; }
python recipes/oes_maniskill.py eval.clip_actions=false oes.seed=11 oes.num_updates=28 oes.resume=true eval.every=0 eval.baseline=false eval.final_episodes=0 env.parallel=false run_dir=$R logger.progress=false oes.lr_schedule=step 'oes.lr_milestones=[12]' 'oes.actor_checkpoints=[12,16]' oes.keep_best=true oes.step_check.final=true > /work/runs/last_s11_28.log 2>&1
ev $R/oes_actor.pt $E/last_s11_28.json
echo done > /work/runs/resume11.done
