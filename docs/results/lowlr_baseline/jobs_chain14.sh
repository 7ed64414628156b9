#!/bin/bash
# chain14.sh S: the ES baseline (oes.feedback_baseline=mean) with Adam 3e-5 from the start (constant), 20 updates,
# keep_best + step_check.final, actor checkpoints after 12 and 16; then fresh evals (seed 456, n=1000) of last (oes_actor.pt) and kept (oes_actor_best.pt)
S=$1
cd /work/main && source .venv/bin/activate && export OMP_NUM_THREADS=1
E=/work/runs/eval; R=/work/runs/lowlr_s$S; rm -rf $R
ev() { python -m torchrl_oes.evaluation --checkpoint $1 --episodes 1000 --scenes fixed --seed 456 --num-envs 1 --json $2 > $2.log 2>&1; }
python recipes/oes_maniskill.py eval.clip_actions=false oes.seed=$S oes.num_updates=20 eval.every=0 eval.baseline=false eval.final_episodes=0 env.parallel=false run_dir=$R logger.progress=false oes.lr=3e-5 oes.lr_schedule=constant 'oes.actor_checkpoints=[12,16]' oes.keep_best=true oes.step_check.final=true oes.feedback_baseline=mean > $R.log 2>&1
ev $R/oes_actor.pt $E/lowlr_s${S}_20.json
ev $R/oes_actor_best.pt $E/lowlr_s${S}_best.json
echo done > /work/runs/chain14_$S.done
