#!/usr/bin/env bash
# Set everything up (idempotent) and run the main job on its embedded default config.
# Extra arguments are Hydra overrides, e.g.  bash scripts/run.sh oes.num_updates=300
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash scripts/setup.sh
# Until recipes/oes_maniskill.py lands, the main job is the environment demo.
if [ -f recipes/oes_maniskill.py ]; then
  exec .venv/bin/python recipes/oes_maniskill.py "$@"
fi
exec .venv/bin/python -m torchrl_oes.envs.demo "$@"
