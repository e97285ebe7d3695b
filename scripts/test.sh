#!/usr/bin/env bash
# The project's test command (README, .ci/run): lint, then the whole test suite with doctests.
#   bash scripts/test.sh                 # everything CI runs (simulator and slow tests included)
#   bash scripts/test.sh -m "not slow"   # the quick subset
#   bash scripts/test.sh -m "not sim"    # no simulator (no Vulkan device needed)
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"
VENV="${VENV:-$here/.venv}"
"$VENV/bin/ruff" check .
"$VENV/bin/ruff" format --check .
# Doctests of the installed package (envs/losses/collectors install inside mpcot_rl).
"$VENV/bin/python" -m pytest --doctest-modules --pyargs mpcot_rl mpcot_rl.envs mpcot_rl.losses \
  mpcot_rl.collectors -q -p no:cacheprovider "$@"
# Two worker processes (pytest-xdist), each test file on one worker so that a file's module-scoped
# fixtures (demo sets, trained checkpoints) are built once; MPCOT_TEST_WORKERS=0 runs in-process.
# --durations: the 25 slowest tests are listed (the CI run has a 30-minute budget on 2 cores).
workers="${MPCOT_TEST_WORKERS:-2}"
xdist=()
if [ "$workers" != "0" ]; then xdist=(-n "$workers" --dist loadfile); fi
"$VENV/bin/python" -m pytest tests "${xdist[@]}" --durations=25 "$@"
