#!/usr/bin/env bash
# The GPU checks in one go, for a machine with CUDA (e.g. a lent device with a few minutes):
#   bash scripts/gpu_check.sh            # after scripts/setup.sh
# 1. what the GPU sim needs (CUDA, SAPIEN's PhysX GPU library: see the README's GPU section);
# 2. the GPU-only tests (batched physx_cuda env, the recipe filling Omega from one batched env);
# 3. batched-env throughput on the GPU sim.
# Each step runs even if an earlier one fails; the exit status is the first failure's.
set -uo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PY=.venv/bin/python
status=0
step() {
    echo "== $*"
    "$@"
    local rc=$?
    if [ "$rc" -ne 0 ] && [ "$status" -eq 0 ]; then status=$rc; fi
}
step nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
step $PY -c "
import torch
from torchrl_oes.envs import physx_gpu_library
path, ready = physx_gpu_library()
print(f'cuda available: {torch.cuda.is_available()}; PhysX GPU library {path}: ' + ('ready' if ready else 'MISSING'))
raise SystemExit(0 if torch.cuda.is_available() and ready else 1)"
OMP_NUM_THREADS=1 step $PY -m pytest -q -p no:cacheprovider -m gpu tests/
step $PY benchmarks/env_throughput.py --num-envs 1024 --sim-backend physx_cuda --repeats 3
exit $status
