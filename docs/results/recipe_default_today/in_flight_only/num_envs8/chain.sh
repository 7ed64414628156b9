#!/bin/bash
# chain.sh RULE_NAME EXTRA: seeds 2 then 3
N=$1; shift
bash /work/runs/ne8/job.sh ${N}_s2 oes.seed=2 "$@"
bash /work/runs/ne8/job.sh ${N}_s3 oes.seed=3 "$@"
