#!/usr/bin/env bash
# Real clients against evla serve: openpi's published client (PyPI openpi-client) and the
# GR00T-protocol client (tools/python/gr00t_client.py), from the pinned virtual environment that
# tools/setup.sh --with-clients makes. Needs build/evla (tools/setup.sh builds it).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$here/tools/setup.sh" --no-build --with-clients
[ -x "$here/build/evla" ] || bash "$here/tools/setup.sh"
cd "$here"
exec "$here/.venv-clients/bin/python" tools/python/test_clients.py --evla build/evla --model models/tiny-gr00t-wrist
