#!/bin/bash
# chain2.sh SEED : after chain.sh SEED, from the 12-update state: resume to 16 at Adam 3e-5, moments kept vs restarted
cd /work/main && source .venv/bin/activate && export OMP_NUM_THREADS=1
S=$1; B=/work/runs/s$S; E=/work/runs/eval
ev() { python -m torchrl_oes.evaluation --checkpoint $1 --episodes 1000 --scenes fixed --seed 456 --num-envs 1 --json $2 > $2.log 2>&1; }
while [ ! -f /work/runs/chain$S.done ]; do sleep 20; done
for V in kept3e-5 reset3e-5; do
  R=/work/runs/s${S}_$V; rm -rf $R; mkdir -p $R; cp $B/oes_state.pt $R/
  X=""; [ $V = reset3e-5 ] && X="oes.resume_optimizer=false"
  python recipes/oes_maniskill.py eval.clip_actions=false oes.seed=$S oes.num_updates=16 oes.lr=3e-5 eval.every=0 eval.baseline=false eval.final_episodes=0 env.parallel=false run_dir=$R logger.progress=false oes.resume=true $X > $R/run16.log 2>&1
  cp $R/oes_actor.pt $R/actor16.pt; cp $R/summary.json $R/summary16.json
  ev $R/actor16.pt $E/s${S}_${V}_16.json
done
echo done > /work/runs/chain2_$S.done
