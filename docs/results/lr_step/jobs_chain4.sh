#!/bin/bash
# chain4.sh SEED : regen to 12 updates (constant lr 1e-4, the seeds command), fresh eval @12,
# then resume at lr 3e-5 (Adam's moments kept) to 16 and 20, fresh eval after each
cd /work/main && source .venv/bin/activate && export OMP_NUM_THREADS=1
S=$1; B=/work/runs/s$S; E=/work/runs/eval; mkdir -p $E
ev() { python -m torchrl_oes.evaluation --checkpoint $1 --episodes 1000 --scenes fixed --seed 456 --num-envs 1 --json $2 > $2.log 2>&1; }
bash /work/jobs/regen.sh $S
cp $B/oes_actor.pt $B/actor12.pt
ev $B/actor12.pt $E/s${S}_12.json
R=/work/runs/s${S}_kept3e-5; rm -rf $R; mkdir -p $R; cp $B/oes_state.pt $R/
for U in 16 20; do
  python recipes/oes_maniskill.py eval.clip_actions=false oes.seed=$S oes.num_updates=$U eval.every=0 eval.baseline=false eval.final_episodes=0 env.parallel=false run_dir=$R logger.progress=false oes.resume=true oes.lr=3e-5 > $R/run$U.log 2>&1
  cp $R/oes_actor.pt $R/actor$U.pt; cp $R/summary.json $R/summary$U.json
  ev $R/actor$U.pt $E/s${S}_kept3e-5_$U.json
done
echo done > /work/runs/chain4_$S.done
