#!/usr/bin/env bash
# Set everything up (idempotent) and run the main job on its embedded default config.
# Extra arguments are Hydra overrides, e.g.  bash scripts/run.sh oes.num_updates=300 env.scenes.mode=pool
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash scripts/setup.sh
exec .venv/bin/python recipes/oes_maniskill.py "$@"
