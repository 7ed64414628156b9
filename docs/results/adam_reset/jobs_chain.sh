#!/bin/bash
# chain.sh SEED : after regen.sh SEED, fresh eval @12, then kept vs reset Adam moments to 16 and 20
cd /work/main && source .venv/bin/activate && export OMP_NUM_THREADS=1
S=$1; B=/work/runs/s$S; E=/work/runs/eval; mkdir -p $E
ev() { python -m torchrl_oes.evaluation --checkpoint $1 --episodes 1000 --scenes fixed --seed 456 --num-envs 1 --json $2 > $2.log 2>&1; }
while [ ! -f $B/summary.json ]; do sleep 30; done
cp $B/oes_actor.pt $B/actor12.pt
ev $B/actor12.pt $E/s${S}_12.json
for V in kept reset; do
  R=/work/runs/s${S}_$V; rm -rf $R; mkdir -p $R; cp $B/oes_state.pt $R/
  X=""; [ $V = reset ] && X="oes.resume_optimizer=false"
  for U in 16 20; do
    python recipes/oes_maniskill.py eval.clip_actions=false oes.seed=$S oes.num_updates=$U eval.every=0 eval.baseline=false eval.final_episodes=0 env.parallel=false run_dir=$R logger.progress=false oes.resume=true $X > $R/run$U.log 2>&1
    cp $R/oes_actor.pt $R/actor$U.pt; cp $R/summary.json $R/summary$U.json
    ev $R/actor$U.pt $E/s${S}_${V}_$U.json
    X=""
  done
done
echo done > /work/runs/chain$S.done
