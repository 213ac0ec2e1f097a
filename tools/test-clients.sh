#!/usr/bin/env bash
# Real clients against evla serve: openpi's published client (PyPI openpi-client) and the
# GR00T-protocol client (tools/python/gr00t_client.py); then the simulator under gymnasium's
# Env checker (python/evla_gym.py); then `evla eval --remote` through both servers
# (tools/test-remote-eval.sh); from the pinned virtual environment that
# tools/setup.sh --with-clients makes. Needs build/evla (tools/setup.sh builds it).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$here/tools/setup.sh" --no-build --with-clients
[ -x "$here/build/evla" ] || bash "$here/tools/setup.sh"
cd "$here"
"$here/.venv-clients/bin/python" tools/python/test_clients.py --evla build/evla --model models/tiny-gr00t-wrist
# The simulator as a gymnasium.Env (python/evla_gym.py over import evla).
[ -n "$(ls build/python/evla*.so 2>/dev/null)" ] || { echo "test-clients: build/python/evla*.so missing (pybind11-dev, tools/setup.sh)" >&2; exit 1; }
PYTHONPATH="$here/build/python:$here/python" "$here/.venv-clients/bin/python" tools/python/test_gym_env.py
# evla eval --remote through both servers equals the in-process evaluation.
bash "$here/tools/test-remote-eval.sh"
