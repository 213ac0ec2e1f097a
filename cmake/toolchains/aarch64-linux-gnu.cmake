# Cross build for 64-bit Arm Linux (Jetson Orin, Raspberry Pi 5, RK3588, any aarch64 board) with
# Debian's cross toolchain and multiarch arm64 packages:
#
#   apt-get install crossbuild-essential-arm64 qemu-user
#   dpkg --add-architecture arm64 && apt-get update
#   apt-get install libopenblas-dev:arm64 libvulkan-dev:arm64 mesa-vulkan-drivers:arm64 libccd2:arm64
#   ODE: extracted, not installed (see EVLA_CROSS_DEPS below)
#   cmake -S . -B build-aarch64 -G Ninja -DCMAKE_TOOLCHAIN_FILE=cmake/toolchains/aarch64-linux-gnu.cmake \
#         -DCMAKE_BUILD_TYPE=Release -DEVLA_NATIVE=OFF -DEVLA_CROSS_DEPS=$PWD/build-aarch64/arm64-deps \
#         [-DEVLA_MCPU=cortex-a78ae|cortex-a76]
#
# tools/cross-build.sh does all of this. There is no separate sysroot: Debian multiarch puts the
# arm64 libraries in /usr/lib/aarch64-linux-gnu and the arch-specific headers in
# /usr/include/aarch64-linux-gnu, which the Debian cross compiler searches by itself; header-only
# libraries (Eigen, nlohmann-json, CLI11, doctest, stb, Vulkan headers, msgpack-c++, Boost's Beast
# and Asio for evla serve) are shared with the host.
# Another toolchain prefix (e.g. a vendor's) can be given with -DEVLA_CROSS_PREFIX=/path/to/aarch64-linux-gnu-.

set(CMAKE_SYSTEM_NAME Linux)
set(CMAKE_SYSTEM_PROCESSOR aarch64)

set(EVLA_CROSS_PREFIX "aarch64-linux-gnu-" CACHE STRING "prefix of the cross compiler executables")
set(CMAKE_C_COMPILER ${EVLA_CROSS_PREFIX}gcc)
set(CMAKE_CXX_COMPILER ${EVLA_CROSS_PREFIX}g++)
set(CMAKE_LIBRARY_ARCHITECTURE aarch64-linux-gnu)

# The cross toolchain's own libc/libstdc++ live in /usr/aarch64-linux-gnu; the arm64 -dev packages
# in the multiarch directories under /usr (searched through CMAKE_LIBRARY_ARCHITECTURE).
set(CMAKE_FIND_ROOT_PATH /usr/aarch64-linux-gnu)
# Programs (glslangValidator, ccache, pkg-config) are HOST tools: never look for them in the target root.
set(CMAKE_FIND_ROOT_PATH_MODE_PROGRAM NEVER)
# Libraries, headers and packages: the target root and the multiarch paths of / (BOTH). Only
# lib/aarch64-linux-gnu holds arm64 libraries, so an x86-64 one is never picked up.
set(CMAKE_FIND_ROOT_PATH_MODE_LIBRARY BOTH)
set(CMAKE_FIND_ROOT_PATH_MODE_INCLUDE BOTH)
set(CMAKE_FIND_ROOT_PATH_MODE_PACKAGE BOTH)

# Debian 12's libode-dev/libode8 are not Multi-Arch: same, so libode-dev:arm64 cannot be installed
# next to the host's libode-dev (installing one removes the other). tools/cross-build.sh extracts
# the arm64 .debs into EVLA_CROSS_DEPS (default <build dir>/arm64-deps) instead; pkg-config (used
# only for ODE) then reads that root. Without EVLA_CROSS_DEPS: the system's arm64 .pc files.
set(EVLA_CROSS_DEPS "" CACHE PATH "extracted arm64 packages that cannot be co-installed (ODE)")
list(APPEND CMAKE_TRY_COMPILE_PLATFORM_VARIABLES EVLA_CROSS_PREFIX EVLA_CROSS_DEPS)
set(ENV{PKG_CONFIG_PATH} "")
if(EVLA_CROSS_DEPS)
  set(ENV{PKG_CONFIG_LIBDIR} "${EVLA_CROSS_DEPS}/usr/lib/aarch64-linux-gnu/pkgconfig")
  set(ENV{PKG_CONFIG_SYSROOT_DIR} "${EVLA_CROSS_DEPS}")
else()
  set(ENV{PKG_CONFIG_LIBDIR} "/usr/lib/aarch64-linux-gnu/pkgconfig:/usr/share/pkgconfig")
endif()

# ctest (and any try_run) runs the aarch64 binaries under qemu-user. With the multiarch libc6:arm64
# installed (/lib/ld-linux-aarch64.so.1; tools/cross-build.sh installs it) qemu runs WITHOUT -L:
# with qemu 7.2 (Debian 12), `-L /usr/aarch64-linux-gnu` makes every program that starts a thread
# hang (a bare std::thread create+join never returns; docs/BOARDS.md, "Known failures").
# -L /usr/aarch64-linux-gnu (the cross toolchain's libc) only when the multiarch loader is missing.
if(EXISTS /usr/bin/qemu-aarch64)
  set(_evla_qemu /usr/bin/qemu-aarch64)
elseif(EXISTS /usr/bin/qemu-aarch64-static)
  set(_evla_qemu /usr/bin/qemu-aarch64-static)
endif()
if(_evla_qemu AND EXISTS /lib/ld-linux-aarch64.so.1)
  set(CMAKE_CROSSCOMPILING_EMULATOR ${_evla_qemu})
elseif(_evla_qemu)
  set(CMAKE_CROSSCOMPILING_EMULATOR ${_evla_qemu};-L;/usr/aarch64-linux-gnu)
endif()
