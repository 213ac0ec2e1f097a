#!/usr/bin/env bash
# Installs the Debian packages the project needs (idempotent) and builds build/.
# Usage: tools/setup.sh [--no-build] [--with-python] [--with-clients] [--with-peers] [--cross-arm64]
#   --with-clients: also the virtual environment .venv-clients with the pinned PyPI clients of
#   evla serve (tools/python/requirements-clients.txt: openpi-client, pyzmq, ...), which
#   tools/test-clients.sh uses.
#   --with-peers: also .venv-peers with the pinned peer runtimes of tools/bench-report --peers
#   (tools/python/requirements-peers.txt: onnxruntime, openvino, torch 2; ~5 GB, since PyPI's
#   torch brings its CUDA libraries). Never needed to build or test.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
build=1 python=0 clients=0 peers=0
for a in "$@"; do
  case "$a" in
    --no-build) build=0 ;;
    --with-python) python=1 ;;
    --with-clients) clients=1 ;;
    --with-peers) peers=1 ;;
    *) echo "setup.sh: unknown option $a" >&2; exit 2 ;;
  esac
done

pkgs=(cmake ninja-build g++ pkg-config ccache libeigen3-dev libopenblas-dev nlohmann-json3-dev
      libcli11-dev doctest-dev libstb-dev libode-dev libbenchmark-dev libmsgpack-cxx-dev libboost-dev
      cppzmq-dev libzmq3-dev pybind11-dev python3-dev python3-numpy libvulkan-dev glslang-tools mesa-vulkan-drivers vulkan-validationlayers vulkan-tools
      clang libclang-rt-14-dev jq libopenmpi-dev openmpi-bin)  # clang: the libFuzzer targets (tools/fuzz); jq: tools/results, tools/run-main.sh
# libopenmpi-dev, openmpi-bin: evla eval under mpirun (docs/SCALING.md)
# matplotlib: bench-report plots; websockets, msgpack: tools/python/serve_client.py (evla serve);
# zmq, msgpack: tools/python/gr00t_client.py (evla serve --protocol gr00t)
[ "$clients" = 1 ] || [ "$peers" = 1 ] && pkgs+=(python3-venv)
[ "$python" = 1 ] && pkgs+=(python3-torch python3-numpy python3-matplotlib python3-websockets python3-msgpack python3-zmq python3-msgpack-numpy)

missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ "${#missing[@]}" -gt 0 ]; then
  echo "setup: installing ${missing[*]}"
  sudo_cmd=""
  [ "$(id -u)" -ne 0 ] && sudo_cmd="sudo"
  $sudo_cmd apt-get update -q
  DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -q --no-install-recommends "${missing[@]}"
else
  echo "setup: all Debian packages present"
fi

# make_venv NAME WHAT: .venv-NAME from tools/python/requirements-NAME.txt, remade when the list changes.
make_venv() {
  local venv="$here/.venv-$1" req="$here/tools/python/requirements-$1.txt"
  if ! cmp -s "$req" "$venv/requirements-$1.txt" 2>/dev/null; then
    echo "setup: making $venv ($2 from PyPI)"
    rm -rf "$venv"
    /usr/bin/python3 -m venv "$venv"
    "$venv/bin/pip" install -q --disable-pip-version-check -r "$req"
    cp "$req" "$venv/requirements-$1.txt"
  else
    echo "setup: $venv is up to date"
  fi
}
[ "$clients" = 1 ] && make_venv clients "pinned clients of evla serve"
[ "$peers" = 1 ] && make_venv peers "pinned peer runtimes of tools/bench-report --peers"

# ccache hashes absolute paths; a base dir makes fresh clones (CI) hit the cache of earlier builds.
export CCACHE_BASEDIR="${CCACHE_BASEDIR:-$here}"
if [ "$build" = 1 ]; then
  cmake -S "$here" -B "$here/build" -G Ninja -DCMAKE_BUILD_TYPE=Release
  cmake --build "$here/build" -j"$(nproc)"
fi
