#!/bin/bash
# chain16.sh W S: after chain14's seed-W run and its eval of the last policy (the kept one is the same, best after 20),
# skip its eval of oes_actor_best.pt and run chain14.sh on training seed S
W=$1; S=$2
while [ ! -f /work/runs/eval/lowlr_s${W}_20.json ]; do sleep 10; done
sleep 8; pkill -f "lowlr_s${W}_best.json"
while [ ! -f /work/runs/chain14_$W.done ]; do sleep 5; done
exec /work/jobs/chain14.sh $S
