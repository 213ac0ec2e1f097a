#!/usr/bin/env bash
# Cross-compiles the runtime for aarch64 (arm64) Linux boards into build-aarch64/ and, optionally,
# runs the aarch64 test suite under qemu-user. Debian 12 host; needs root or sudo for apt-get.
#
# Usage: tools/cross-build.sh [--mcpu CPU] [--test none|cpu|full] [--no-install] [--no-vulkan]
#                             [--build-dir DIR] [-j N]
#   --mcpu CPU     tune for a board's core: cortex-a78ae (Jetson Orin), cortex-a76 (Raspberry Pi 5,
#                  RK3588), or the aliases orin | rpi5 | rk3588; any other -mcpu GCC accepts also
#                  works. Default: none (generic ARMv8-A, runs on every aarch64 CPU).
#   --test         none (default): only build. cpu (what CI runs; 'quick' is the old name): every
#                  test case except the Vulkan ones under qemu-aarch64 (EVLA_QEMU_CPU below).
#                  full: ctest in the build dir (the whole doctest suite, Vulkan on arm64 lavapipe
#                  included; without the arm64 validation layer the Vulkan tests run without it).
#                  All under OPENBLAS_NUM_THREADS=1 (threaded OpenBLAS hangs under qemu-user).
#   --no-install   do not touch apt (the packages are already there).
#   --no-vulkan    configure with -DEVLA_VULKAN=OFF.
#   --build-dir    default build-aarch64 (relative to the repository root).
#   -j N           parallel build jobs (default: nproc).
#
# What it does: adds the arm64 dpkg architecture, installs the cross compiler, qemu-user and the
# arm64 -dev packages that are missing (OpenBLAS, Vulkan loader, Mesa lavapipe, ZeroMQ's libzmq
# for evla serve --protocol gr00t; the header-only libraries, msgpack-c++, Boost's Beast/Asio and
# cppzmq's zmq.hpp of evla serve included, come from the host packages), extracts ODE for arm64 into <build dir>/arm64-deps (it
# cannot be installed next to the host's ODE), configures with cmake/toolchains/aarch64-linux-gnu.cmake
# (Release, EVLA_NATIVE=OFF, shaders compiled by the HOST glslangValidator) and builds.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"

mcpu="" test=none install=1 vulkan=ON bdir=build-aarch64 jobs="$(nproc)"
while [ $# -gt 0 ]; do
  case "$1" in
    --mcpu) mcpu="${2:?--mcpu needs a value}"; shift ;;
    --mcpu=*) mcpu="${1#--mcpu=}" ;;
    --test) test="${2:?--test needs none|cpu|full}"; shift ;;
    --test=*) test="${1#--test=}" ;;
    --no-install) install=0 ;;
    --no-vulkan) vulkan=OFF ;;
    --build-dir) bdir="${2:?--build-dir needs a value}"; shift ;;
    -j) jobs="${2:?-j needs a value}"; shift ;;
    -j*) jobs="${1#-j}" ;;
    -h|--help) sed -n '2,24p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "cross-build.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
  shift
done
case "$mcpu" in
  orin) mcpu=cortex-a78ae ;;
  rpi5|rk3588) mcpu=cortex-a76 ;;
esac
case "$test" in quick) test=cpu ;; esac
case "$test" in none|cpu|full) ;; *) echo "cross-build.sh: --test none|cpu|full" >&2; exit 2 ;; esac
case "$bdir" in /*) ;; *) bdir="$here/$bdir" ;; esac

# The CPU suite under qemu (a doctest filter): every test case but "vulkan:*" (lavapipe's LLVM JIT
# under qemu is slow, docs/BOARDS.md): kernels (the NEON path), model goldens, policy, scheduler,
# PPO, simulator, io, bench, soak. Keep in sync with docs/BOARDS.md.
EVLA_QEMU_CPU="${EVLA_QEMU_CPU:-${EVLA_QEMU_QUICK:---test-case-exclude=vulkan:*}}"

sudo_cmd=""
[ "$(id -u)" -ne 0 ] && sudo_cmd="sudo"
installed() { dpkg-query -W -f='${Status}' "$1" 2>/dev/null | grep -q "install ok installed"; }

if [ "$install" = 1 ]; then
  need_update=0
  if ! dpkg --print-foreign-architectures | grep -qx arm64; then
    echo "cross-build: adding the arm64 dpkg architecture"
    $sudo_cmd dpkg --add-architecture arm64
    need_update=1
  fi
  host_pkgs=(cmake ninja-build pkg-config ccache crossbuild-essential-arm64 qemu-user glslang-tools
             libeigen3-dev nlohmann-json3-dev libcli11-dev doctest-dev libstb-dev libvulkan-dev
             libmsgpack-cxx-dev libboost-dev cppzmq-dev)
  # Only Multi-Arch: same packages are installed for arm64 (they coexist with the amd64 ones).
  # NEVER libode-dev:arm64 / libode8:arm64: they are not Multi-Arch: same, and installing them
  # removes the host's libode-dev (breaking every host build on the machine); they are extracted
  # into the build dir below instead. libccd2 is ODE's dependency (Multi-Arch: same).
  arm_pkgs=(libopenblas-dev:arm64 libvulkan-dev:arm64 mesa-vulkan-drivers:arm64 libbenchmark-dev:arm64
            libccd2:arm64 libstdc++6:arm64 libc6:arm64 libzmq3-dev:arm64)
  missing=()
  for p in "${host_pkgs[@]}" "${arm_pkgs[@]}"; do installed "$p" || missing+=("$p"); done
  if [ "${#missing[@]}" -gt 0 ]; then
    echo "cross-build: installing ${missing[*]}"
    # A package list without arm64 indexes cannot install :arm64 packages: update when needed.
    if [ "$need_update" = 1 ] || ! apt-cache show libopenblas-dev:arm64 >/dev/null 2>&1; then
      $sudo_cmd apt-get update -q
    fi
    # Never let apt remove a package to make room (an arm64 package that is not Multi-Arch: same
    # would remove its host twin): simulate first and stop if anything would be removed.
    removals="$(apt-get install -s --no-install-recommends "${missing[@]}" 2>/dev/null | sed -n 's/^Remv \([^ ]*\).*/\1/p')"
    if [ -n "$removals" ]; then
      echo "cross-build: installing ${missing[*]} would remove: $removals; not installing" >&2; exit 1
    fi
    DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -q --no-install-recommends "${missing[@]}"
  else
    echo "cross-build: all host and arm64 packages present"
  fi
fi

# ODE for arm64, extracted (not installed) into $bdir/arm64-deps: see arm_pkgs above.
deps="$bdir/arm64-deps"
if [ ! -e "$deps/usr/lib/aarch64-linux-gnu/libode.so" ] || [ ! -e "$deps/usr/lib/aarch64-linux-gnu/pkgconfig/ode.pc" ]; then
  echo "cross-build: extracting libode8:arm64 and libode-dev:arm64 into $deps"
  dl="$(mktemp -d)"; chmod 755 "$dl"
  (cd "$dl" && apt-get download -q libode8:arm64 libode-dev:arm64) ||
    { echo "cross-build: apt-get download libode8:arm64 libode-dev:arm64 failed (arm64 indexes: dpkg --add-architecture arm64 && apt-get update)" >&2; exit 1; }
  mkdir -p "$deps"
  for f in "$dl"/*.deb; do dpkg-deb -x "$f" "$deps"; done
  rm -rf "$dl"
fi

command -v aarch64-linux-gnu-g++ >/dev/null ||
  { echo "cross-build: aarch64-linux-gnu-g++ not found (apt-get install crossbuild-essential-arm64)" >&2; exit 1; }
if [ -n "$mcpu" ] && ! echo 'int main(){}' | aarch64-linux-gnu-g++ -mcpu="$mcpu" -x c++ -fsyntax-only - 2>/dev/null; then
  echo "cross-build: aarch64-linux-gnu-g++ does not accept -mcpu=$mcpu" >&2; exit 2
fi

# ccache keyed on paths relative to the checkout, so another clone reuses the objects.
export CCACHE_BASEDIR="${CCACHE_BASEDIR:-$here}"
t0=$(date +%s)
cmake -S "$here" -B "$bdir" -G Ninja \
  -DCMAKE_TOOLCHAIN_FILE="$here/cmake/toolchains/aarch64-linux-gnu.cmake" \
  -DCMAKE_BUILD_TYPE=Release -DEVLA_NATIVE=OFF -DEVLA_MCPU="$mcpu" -DEVLA_VULKAN="$vulkan" \
  -DEVLA_CROSS_DEPS="$deps"
# Without --test only the evla binary is built (the test binary is built for --test).
if [ "$test" = none ]; then cmake --build "$bdir" -j"$jobs" --target evla; else cmake --build "$bdir" -j"$jobs"; fi
t1=$(date +%s)
echo "cross-build: built $bdir/evla$([ "$test" = none ] || echo " and evla_tests") (aarch64${mcpu:+, -mcpu=$mcpu}) in $((t1 - t0)) s"
file "$bdir/evla" 2>/dev/null || true

if [ "$test" != none ]; then
  command -v qemu-aarch64 >/dev/null ||
    { echo "cross-build: qemu-aarch64 not found (apt-get install qemu-user)" >&2; exit 1; }
  if [ "$test" = full ]; then
    # The Vulkan tests enable Khronos validation; without the arm64 layer they run without it.
    if ! ls /usr/lib/aarch64-linux-gnu/libVkLayer_khronos_validation.so >/dev/null 2>&1; then
      echo "cross-build: no arm64 validation layer: the Vulkan tests run with EVLA_VULKAN_NO_VALIDATION=1"
      export EVLA_VULKAN_NO_VALIDATION=1
    fi
    (cd "$bdir" && ctest --output-on-failure)
  else
    echo "cross-build: CPU suite under qemu: evla_tests $EVLA_QEMU_CPU"
    (cd "$bdir" && OPENBLAS_NUM_THREADS=1 EVLA_SOURCE_DIR="$here" \
       qemu-aarch64 ./evla_tests "$EVLA_QEMU_CPU")   # no -L: see the toolchain file
  fi
  echo "cross-build: qemu tests ($test) passed in $(( $(date +%s) - t1 )) s"
fi
