#!/usr/bin/env bash
# The GPU checks in one go, for a machine with CUDA (e.g. a lent device with a few minutes):
#   bash scripts/gpu_check.sh            # after scripts/setup.sh
# 1. what the GPU sim needs (CUDA, SAPIEN's PhysX GPU library: see the README's GPU section);
# 2. the GPU-only tests (batched physx_cuda env, the recipe filling Omega from one batched env);
# 3. batched-env throughput on the GPU sim;
# 4. GPU memory over 30 eval-env create / close cycles (the loop makes one per evaluation).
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
# 4. the Online-ES loop builds a new eval env at each evaluation: GPU memory over 30 create / close cycles
step $PY - <<'PYEOF'
import torch
from torchrl_oes.evaluation import make_policy_env
from torchrl_oes.modules import make_flow_actor

actor = make_flow_actor(35, 4, 8, hidden=32, depth=1, num_steps=2).to("cuda")
used = []
for i in range(30):
    env = make_policy_env(actor, "PushCube-v1", num_envs=64, sim_backend="physx_cuda", scenes="fixed",
                          max_episode_steps=16)
    with torch.no_grad():
        env.rollout(2, actor)
    env.close()
    free, total = torch.cuda.mem_get_info()
    used.append((total - free) / 2**20)
print("GPU memory used after each cycle (MiB):", [round(u) for u in used])
growth = used[-1] - used[4]
print(f"growth from cycle 5 to 30: {growth:.0f} MiB")
raise SystemExit(1 if growth > 1024 else 0)
PYEOF
exit $status
