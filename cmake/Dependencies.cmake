# Every dependency comes from Debian; a missing one stops configure naming the package to install.
find_package(PkgConfig)
set(THREADS_PREFER_PTHREAD_FLAG ON)
find_package(Threads REQUIRED)

macro(evla_require found package what)
  if(NOT ${found})
    message(FATAL_ERROR "${what} not found: install the Debian package '${package}' "
                        "(apt-get install ${package}, or run tools/setup.sh)")
  endif()
endmacro()

# OpenBLAS (cblas_sgemm, openblas_set_num_threads).
find_path(OPENBLAS_INCLUDE_DIR cblas.h PATH_SUFFIXES openblas openblas-pthread
          HINTS /usr/include/${CMAKE_LIBRARY_ARCHITECTURE}/openblas-pthread /usr/include/${CMAKE_LIBRARY_ARCHITECTURE})
find_library(OPENBLAS_LIBRARY NAMES openblas openblasp
             HINTS /usr/lib/${CMAKE_LIBRARY_ARCHITECTURE}/openblas-pthread)
if(OPENBLAS_INCLUDE_DIR AND OPENBLAS_LIBRARY)
  set(OPENBLAS_FOUND TRUE)
endif()
evla_require(OPENBLAS_FOUND libopenblas-dev "OpenBLAS")
add_library(evla::openblas INTERFACE IMPORTED)
target_include_directories(evla::openblas INTERFACE ${OPENBLAS_INCLUDE_DIR})
target_link_libraries(evla::openblas INTERFACE ${OPENBLAS_LIBRARY})

find_package(Eigen3 3.3 QUIET NO_MODULE)
evla_require(Eigen3_FOUND libeigen3-dev "Eigen3")

find_package(nlohmann_json 3 QUIET)
evla_require(nlohmann_json_FOUND nlohmann-json3-dev "nlohmann-json")

find_package(CLI11 QUIET)
if(NOT CLI11_FOUND)
  find_path(CLI11_INCLUDE_DIR CLI/CLI.hpp)
  if(CLI11_INCLUDE_DIR)
    set(CLI11_FOUND TRUE)
    add_library(CLI11::CLI11 INTERFACE IMPORTED)
    target_include_directories(CLI11::CLI11 INTERFACE ${CLI11_INCLUDE_DIR})
  endif()
endif()
evla_require(CLI11_FOUND libcli11-dev "CLI11")

find_path(DOCTEST_INCLUDE_DIR doctest/doctest.h)
if(DOCTEST_INCLUDE_DIR)
  set(DOCTEST_FOUND TRUE)
endif()
evla_require(DOCTEST_FOUND doctest-dev "doctest")
add_library(evla::doctest INTERFACE IMPORTED)
target_include_directories(evla::doctest INTERFACE ${DOCTEST_INCLUDE_DIR})

find_path(STB_INCLUDE_DIR stb_image_write.h PATH_SUFFIXES stb)
if(STB_INCLUDE_DIR)
  set(STB_FOUND TRUE)
endif()
evla_require(STB_FOUND libstb-dev "stb")
add_library(evla::stb INTERFACE IMPORTED)
target_include_directories(evla::stb INTERFACE ${STB_INCLUDE_DIR})

# ODE in double precision (Debian's libode-dev is built with dDOUBLE).
if(PKG_CONFIG_FOUND)
  pkg_check_modules(ODE QUIET ode)
endif()
evla_require(ODE_FOUND libode-dev "ODE")
add_library(evla::ode INTERFACE IMPORTED)
target_include_directories(evla::ode INTERFACE ${ODE_INCLUDE_DIRS})
target_link_libraries(evla::ode INTERFACE ${ODE_LINK_LIBRARIES})
target_compile_options(evla::ode INTERFACE ${ODE_CFLAGS_OTHER})

# evla serve (serve/): msgpack-c++ (header-only; used without its Boost adaptors) and Boost's
# header-only Beast and Asio. Header-only, so the host's packages serve the aarch64 cross build too.
find_path(MSGPACK_INCLUDE_DIR msgpack.hpp)
if(MSGPACK_INCLUDE_DIR AND EXISTS "${MSGPACK_INCLUDE_DIR}/msgpack/v2/parse.hpp")
  set(MSGPACK_FOUND TRUE)
endif()
evla_require(MSGPACK_FOUND libmsgpack-cxx-dev "msgpack-c++ (msgpack.hpp with the v2 visitor API)")
add_library(evla::msgpack INTERFACE IMPORTED)
target_include_directories(evla::msgpack INTERFACE ${MSGPACK_INCLUDE_DIR})
target_compile_definitions(evla::msgpack INTERFACE MSGPACK_NO_BOOST)

find_path(BEAST_INCLUDE_DIR boost/beast/websocket.hpp)
if(BEAST_INCLUDE_DIR AND EXISTS "${BEAST_INCLUDE_DIR}/boost/asio.hpp")
  set(BEAST_FOUND TRUE)
endif()
evla_require(BEAST_FOUND libboost-dev "Boost.Beast and Boost.Asio (Boost 1.74 headers)")
add_library(evla::beast INTERFACE IMPORTED)
target_include_directories(evla::beast INTERFACE ${BEAST_INCLUDE_DIR})
target_link_libraries(evla::beast INTERFACE Threads::Threads)
target_compile_definitions(evla::beast INTERFACE BOOST_ASIO_NO_DEPRECATED BOOST_BEAST_USE_STD_STRING_VIEW)

# evla serve --protocol gr00t: ZeroMQ (libzmq, a compiled library) through cppzmq's header.
find_path(CPPZMQ_INCLUDE_DIR zmq.hpp)
if(CPPZMQ_INCLUDE_DIR AND EXISTS "${CPPZMQ_INCLUDE_DIR}/zmq_addon.hpp")
  set(CPPZMQ_FOUND TRUE)
endif()
evla_require(CPPZMQ_FOUND cppzmq-dev "cppzmq (zmq.hpp, the C++ binding of ZeroMQ)")
find_path(ZMQ_INCLUDE_DIR zmq.h)
find_library(ZMQ_LIBRARY zmq)
if(ZMQ_INCLUDE_DIR AND ZMQ_LIBRARY)
  set(ZMQ_FOUND TRUE)
endif()
evla_require(ZMQ_FOUND libzmq3-dev "ZeroMQ (libzmq)")
add_library(evla::zmq INTERFACE IMPORTED)
target_include_directories(evla::zmq INTERFACE ${CPPZMQ_INCLUDE_DIR} ${ZMQ_INCLUDE_DIR})
target_link_libraries(evla::zmq INTERFACE ${ZMQ_LIBRARY} Threads::Threads)
