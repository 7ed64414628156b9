#!/bin/bash
# chain13.sh: seed 9's last-point run (this install, 20 updates, J as given) resumed to 28 with the ES baseline
# (oes.feedback_baseline=mean): chain11.sh A on seed 9
cd /work/main && source .venv/bin/activate && export OMP_NUM_THREADS=1
while [ ! -f /work/runs/chain11_B.done ]; do sleep 20; done
E=/work/runs/eval; R=/work/runs/base_s9_28; rm -rf $R; cp -r /work/runs/last_s9 $R
ev() { python -m torchrl_oes.evaluation --checkpoint $1 --episodes 1000 --scenes fixed --seed 456 --num-envs 1 --json $2 > $2.log 2>&1; }
python recipes/oes_maniskill.py eval.clip_actions=false oes.seed=9 eval.every=0 eval.baseline=false eval.final_episodes=0 env.parallel=false logger.progress=false oes.lr_schedule=step 'oes.lr_milestones=[12]' 'oes.actor_checkpoints=[12,16]' oes.keep_best=true oes.step_check.final=true oes.feedback_baseline=mean oes.num_updates=28 oes.resume=true run_dir=$R > $R.log 2>&1
ev $R/oes_actor.pt $E/base_s9_28.json
echo done > /work/runs/chain13.done
