cmake_minimum_required(VERSION 3.20)
project(ElegantVLA LANGUAGES C CXX VERSION 0.1.0)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

option(EVLA_NATIVE "Compile with -march=native (host builds only; never for cross builds)" ON)
option(EVLA_VULKAN "Build the Vulkan compute backend" ON)
option(EVLA_ASAN "AddressSanitizer + UndefinedBehaviorSanitizer" OFF)
option(EVLA_TSAN "ThreadSanitizer" OFF)
option(EVLA_FUZZ "libFuzzer targets in tests/fuzz (clang only; see tools/fuzz)" OFF)
set(EVLA_MPI AUTO CACHE STRING "MPI ranks for evla eval and train-scheduler (docs/SCALING.md): AUTO (on when Open MPI is found, off for cross builds), ON, OFF")
set(EVLA_MCPU "" CACHE STRING "-mcpu for cross builds (e.g. cortex-a78ae, cortex-a76)")

find_program(CCACHE_PROGRAM ccache)
if(CCACHE_PROGRAM)
  set(CMAKE_CXX_COMPILER_LAUNCHER ${CCACHE_PROGRAM})
  set(CMAKE_C_COMPILER_LAUNCHER ${CCACHE_PROGRAM})
endif()

include(cmake/Dependencies.cmake)
# Position-independent static libraries, so that python/ (import evla) can link them into a module.
set(CMAKE_POSITION_INDEPENDENT_CODE ON)

add_compile_options(-Wall -Wextra -Wno-unused-parameter)
if(EVLA_NATIVE AND NOT CMAKE_CROSSCOMPILING)
  add_compile_options(-march=native)
endif()
if(EVLA_MCPU)
  add_compile_options(-mcpu=${EVLA_MCPU})
endif()
if(EVLA_ASAN)
  add_compile_options(-fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=undefined)
  add_link_options(-fsanitize=address,undefined)
endif()
if(EVLA_TSAN)
  add_compile_options(-fsanitize=thread -fno-omit-frame-pointer)
  add_link_options(-fsanitize=thread)
endif()
if(EVLA_FUZZ)
  if(NOT CMAKE_CXX_COMPILER_ID MATCHES "Clang")
    message(FATAL_ERROR "EVLA_FUZZ needs clang (Debian packages clang and libclang-rt-14-dev): "
                        "configure with -DCMAKE_C_COMPILER=clang -DCMAKE_CXX_COMPILER=clang++")
  endif()
  # Coverage instrumentation for every library; the fuzz executables link libFuzzer's main.
  add_compile_options(-fsanitize=fuzzer-no-link,address,undefined -fno-omit-frame-pointer -Wno-unknown-pragmas
                      -fno-sanitize-recover=undefined)
  add_link_options(-fsanitize=address,undefined)
endif()

# One library per folder (docs/ARCHITECTURE.md). Sources are globbed so each part's files stay local to it.
# core/: error, tensor, arena, thread pool, noise, checked parsing, output files, f16 conversions.
file(GLOB EVLA_CORE_SRC CONFIGURE_DEPENDS core/*.cpp)
add_library(evla_core STATIC ${EVLA_CORE_SRC})
target_include_directories(evla_core PUBLIC ${CMAKE_SOURCE_DIR})
target_link_libraries(evla_core PUBLIC nlohmann_json::nlohmann_json Threads::Threads)
file(GLOB EVLA_KERNELS_SRC CONFIGURE_DEPENDS kernels/*.cpp kernels/cpu/*.cpp)
add_library(evla_kernels STATIC ${EVLA_KERNELS_SRC})
target_include_directories(evla_kernels PUBLIC ${CMAKE_SOURCE_DIR})
target_link_libraries(evla_kernels PUBLIC evla_core evla::openblas Eigen3::Eigen Threads::Threads)

# The Vulkan backend (kernels/vulkan, shaders/) is defined in cmake/Vulkan.cmake: it adds the
# target evla_kernels_vulkan (or nothing when EVLA_VULKAN is OFF / Vulkan is missing).
if(EVLA_VULKAN AND EXISTS ${CMAKE_SOURCE_DIR}/cmake/Vulkan.cmake)
  include(cmake/Vulkan.cmake)
endif()

file(GLOB EVLA_RUNTIME_SRC CONFIGURE_DEPENDS runtime/*.cpp)
add_library(evla_runtime STATIC ${EVLA_RUNTIME_SRC})
target_link_libraries(evla_runtime PUBLIC evla_kernels nlohmann_json::nlohmann_json)
if(TARGET evla_kernels_vulkan)
  target_link_libraries(evla_runtime PUBLIC evla_kernels_vulkan)
  target_compile_definitions(evla_runtime PUBLIC EVLA_HAVE_VULKAN=1)
endif()

file(GLOB EVLA_SCHEDULER_SRC CONFIGURE_DEPENDS scheduler/*.cpp scheduler/ppo/*.cpp)
if(EVLA_SCHEDULER_SRC)
  add_library(evla_scheduler STATIC ${EVLA_SCHEDULER_SRC})
  target_link_libraries(evla_scheduler PUBLIC evla_runtime)
else()
  add_library(evla_scheduler INTERFACE)
  target_link_libraries(evla_scheduler INTERFACE evla_runtime)
endif()

file(GLOB EVLA_SIM_SRC CONFIGURE_DEPENDS sim/*.cpp)
if(EVLA_SIM_SRC)
  add_library(evla_sim STATIC ${EVLA_SIM_SRC})
  target_include_directories(evla_sim PUBLIC ${CMAKE_SOURCE_DIR})
  target_link_libraries(evla_sim PUBLIC evla_core evla::ode evla::stb nlohmann_json::nlohmann_json Threads::Threads)
  # Rendered bytes must not depend on whether the compiler fuses multiply-adds (-march=native).
  target_compile_options(evla_sim PRIVATE -ffp-contract=off)
else()
  add_library(evla_sim INTERFACE)
endif()

# serve/: evla serve, the policy behind a network protocol (openpi's websocket, GR00T's ZeroMQ).
file(GLOB EVLA_SERVE_SRC CONFIGURE_DEPENDS serve/*.cpp)
add_library(evla_serve STATIC ${EVLA_SERVE_SRC})
target_link_libraries(evla_serve PUBLIC evla_scheduler evla_sim evla_runtime evla::msgpack nlohmann_json::nlohmann_json
                      PRIVATE evla::beast evla::zmq)
target_compile_definitions(evla_serve PRIVATE EVLA_VERSION="${PROJECT_VERSION}")

# eval/: the closed loop around a policy (agents, soak, traces, plots, the scheduler trainer's
# episodes and rewards, model sources); bench/: kernel, ladder and schedule benchmarks.
file(GLOB EVLA_EVAL_SRC CONFIGURE_DEPENDS eval/*.cpp)
list(FILTER EVLA_EVAL_SRC EXCLUDE REGEX "/alloc_counter\\.cpp$")
add_library(evla_eval STATIC ${EVLA_EVAL_SRC})
target_link_libraries(evla_eval PUBLIC evla_serve evla_scheduler evla_sim evla_runtime)
# MPI (Debian libopenmpi-dev): eval/ranks.cpp splits evaluations and rollouts across ranks.
if(EVLA_MPI STREQUAL "AUTO")
  if(NOT CMAKE_CROSSCOMPILING)
    find_package(MPI COMPONENTS C QUIET)
  endif()
elseif(EVLA_MPI)
  find_package(MPI COMPONENTS C QUIET)
  evla_require(MPI_C_FOUND libopenmpi-dev "MPI (EVLA_MPI=ON)")
endif()
if(MPI_C_FOUND)
  target_link_libraries(evla_eval PRIVATE MPI::MPI_C)
  set_source_files_properties(${CMAKE_SOURCE_DIR}/eval/ranks.cpp PROPERTIES COMPILE_DEFINITIONS EVLA_HAVE_MPI=1)
  message(STATUS "MPI: ${MPI_C_LIBRARIES} (evla eval / train-scheduler under mpirun)")
else()
  message(STATUS "MPI: off (evla runs as one process; docs/SCALING.md)")
endif()
file(GLOB EVLA_BENCH_SRC CONFIGURE_DEPENDS bench/*.cpp)
add_library(evla_bench STATIC ${EVLA_BENCH_SRC})
target_link_libraries(evla_bench PUBLIC evla_eval)
# Google Benchmark (Debian libbenchmark-dev) drives `evla bench kernels` (bench/bench_kernels.cpp).
find_package(benchmark QUIET)
evla_require(benchmark_FOUND libbenchmark-dev "Google Benchmark")
target_link_libraries(evla_bench PUBLIC benchmark::benchmark)
# tools/evla: cmd_*.cpp are the subcommands (self-registering) and main.cpp; the other files are
# the option helpers the commands share (library evla_tool, also used by the tests).
file(GLOB EVLA_TOOL_ALL CONFIGURE_DEPENDS tools/evla/*.cpp)
set(EVLA_TOOL_CMDS ${EVLA_TOOL_ALL})
list(FILTER EVLA_TOOL_CMDS INCLUDE REGEX "/(cmd_[^/]*|main)\\.cpp$")
set(EVLA_TOOL_LIB ${EVLA_TOOL_ALL})
list(FILTER EVLA_TOOL_LIB EXCLUDE REGEX "/(cmd_[^/]*|main)\\.cpp$")
add_library(evla_tool STATIC ${EVLA_TOOL_LIB})
target_link_libraries(evla_tool PUBLIC evla_serve evla_bench evla_eval evla_scheduler evla_sim evla_runtime CLI11::CLI11)
# The malloc-counting interposer (zero-allocation tests, `evla soak`): an object library, so that
# both executables always contain it.
add_library(evla_alloc_counter OBJECT eval/alloc_counter.cpp)
target_include_directories(evla_alloc_counter PUBLIC ${CMAKE_SOURCE_DIR})
add_executable(evla ${EVLA_TOOL_CMDS})
target_link_libraries(evla PRIVATE evla_tool evla_alloc_counter)

# python/: `import evla` (pybind11, Debian pybind11-dev + python3-dev), built as
# build/python/evla*.so when pybind11 is found (never for cross or sanitizer builds). The static libraries
# are then compiled position-independent so the module can link them.
if(NOT CMAKE_CROSSCOMPILING AND NOT EVLA_ASAN AND NOT EVLA_TSAN AND NOT EVLA_FUZZ)
  # Debian's interpreter (with python3-numpy), not another python3 that PATH may put first.
  if(NOT DEFINED Python3_EXECUTABLE AND EXISTS /usr/bin/python3)
    set(Python3_EXECUTABLE /usr/bin/python3)
  endif()
  find_package(Python3 COMPONENTS Interpreter Development.Module QUIET)
  find_package(pybind11 CONFIG QUIET)
endif()
if(pybind11_FOUND AND Python3_FOUND)
  pybind11_add_module(evla_python MODULE python/evla_module.cpp)
  set_target_properties(evla_python PROPERTIES OUTPUT_NAME evla LIBRARY_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/python)
  target_link_libraries(evla_python PRIVATE evla_scheduler evla_sim evla_runtime)
  message(STATUS "import evla: build/python (pybind11 ${pybind11_VERSION})")
elseif(NOT CMAKE_CROSSCOMPILING AND NOT EVLA_ASAN AND NOT EVLA_TSAN AND NOT EVLA_FUZZ)
  message(STATUS "import evla: not built (install pybind11-dev and python3-dev; tools/setup.sh does)")
endif()

enable_testing()
file(GLOB EVLA_TEST_SRC CONFIGURE_DEPENDS tests/*.cpp)
if(NOT TARGET evla_kernels_vulkan)
  # A build without the Vulkan backend (EVLA_VULKAN=OFF) leaves the Vulkan tests out: they
  # cannot link. (A build with it skips them by name at run time when no device exists.)
  list(FILTER EVLA_TEST_SRC EXCLUDE REGEX "/test_vulkan_[^/]*\\.cpp$")
endif()
add_executable(evla_tests ${EVLA_TEST_SRC})
target_link_libraries(evla_tests PRIVATE evla_tool evla_alloc_counter evla::doctest evla::beast evla::zmq)
target_compile_definitions(evla_tests PRIVATE EVLA_SOURCE_DIR="${CMAKE_SOURCE_DIR}")
add_test(NAME evla_tests COMMAND evla_tests)
if(NOT CMAKE_CROSSCOMPILING)
  # The mutation list names code that still exists (tools/mutate --check; docs/ROBUSTNESS.md).
  add_test(NAME mutate_list COMMAND ${CMAKE_SOURCE_DIR}/tools/mutate --check)
endif()
if(MPI_C_FOUND AND MPIEXEC_EXECUTABLE AND NOT CMAKE_CROSSCOMPILING)
  # evla eval under mpirun -np 1 / -np 2 against one process, and a failing rank (tools/test-mpi.sh).
  add_test(NAME mpi_eval COMMAND bash ${CMAKE_SOURCE_DIR}/tools/test-mpi.sh $<TARGET_FILE:evla> ${MPIEXEC_EXECUTABLE})
endif()
set(EVLA_TEST_ENV "EVLA_SOURCE_DIR=${CMAKE_SOURCE_DIR}")
if(CMAKE_CROSSCOMPILING_EMULATOR)
  # Cross builds: ctest runs evla_tests under the emulator (qemu-user, cmake/toolchains/), where
  # threaded OpenBLAS hangs: one OpenBLAS thread.
  list(APPEND EVLA_TEST_ENV "OPENBLAS_NUM_THREADS=1")
endif()
set_tests_properties(evla_tests PROPERTIES ENVIRONMENT "${EVLA_TEST_ENV}")
if(TARGET evla_python)
  # import evla: the module's own checks, and a Python closed loop against evla eval.
  add_test(NAME python_module COMMAND ${Python3_EXECUTABLE} ${CMAKE_SOURCE_DIR}/tools/python/test_evla_module.py
           --evla $<TARGET_FILE:evla> --model ${CMAKE_SOURCE_DIR}/models/tiny-gr00t-wrist)
  set_tests_properties(python_module PROPERTIES ENVIRONMENT "PYTHONPATH=${CMAKE_BINARY_DIR}/python;${EVLA_TEST_ENV}"
                       WORKING_DIRECTORY ${CMAKE_SOURCE_DIR})
endif()

# libFuzzer targets (tests/fuzz/fuzz_<name>.cpp -> fuzz_<name>); run them with tools/fuzz.
if(EVLA_FUZZ)
  file(GLOB EVLA_FUZZ_SRC CONFIGURE_DEPENDS tests/fuzz/fuzz_*.cpp)
  foreach(src ${EVLA_FUZZ_SRC})
    get_filename_component(name ${src} NAME_WE)
    add_executable(${name} ${src})
    target_link_libraries(${name} PRIVATE evla_serve evla_sim evla_runtime)
    target_link_options(${name} PRIVATE -fsanitize=fuzzer)
  endforeach()
endif()
