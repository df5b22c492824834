# The native (host) Crazyflie firmware with this project's on-board app built in.
#
# The firmware's SITL port (CrazySim's, applied to a crazyflie-firmware checkout) builds
# the `cf2` executable with CMake from `sitl_make/`; it has no out-of-tree app support.
# This file adds the app the way the firmware's own make adds one (tools/make/oot.mk):
# the sources of firmware-config/app_failsafe/src, its include folder, and the
# CONFIG_APP_* options of its app-config, plus the firmware's app_handler.c, which
# starts the app task. The app's sources are used as they are, unchanged.
#
# Configure with -DCRAZYFLIE_BASE=<checkout with sitl_make/>; build.sh does all of it.
cmake_minimum_required(VERSION 3.11.0)
project(groundstation_cf2_sitl C)

set(CRAZYFLIE_BASE "" CACHE PATH "crazyflie-firmware checkout with the SITL port applied")
if(NOT EXISTS "${CRAZYFLIE_BASE}/sitl_make/CMakeLists.txt")
  message(FATAL_ERROR "CRAZYFLIE_BASE=${CRAZYFLIE_BASE}: no sitl_make/CMakeLists.txt (apply the SITL port first)")
endif()
set(APP_DIR "${CMAKE_CURRENT_LIST_DIR}/../app_failsafe" CACHE PATH "out-of-tree app to build in")

add_subdirectory("${CRAZYFLIE_BASE}/sitl_make" firmware)

# CONFIG_APP_ENABLE=y, CONFIG_APP_PRIORITY=1, ... as Kconfig would define them.
file(STRINGS "${APP_DIR}/app-config" APP_OPTIONS REGEX "^CONFIG_APP_[A-Z_]+=")
foreach(option IN LISTS APP_OPTIONS)
  string(REGEX MATCH "^([A-Z_]+)=(.*)$" _ "${option}")
  set(value "${CMAKE_MATCH_2}")
  if(value STREQUAL "y")
    set(value 1)
  endif()
  target_compile_definitions(cf2 PRIVATE "${CMAKE_MATCH_1}=${value}")
endforeach()

file(GLOB APP_SOURCES CONFIGURE_DEPENDS "${APP_DIR}/src/*.c")
target_sources(cf2 PRIVATE ${APP_SOURCES} "${CRAZYFLIE_BASE}/src/modules/src/app_handler.c")
target_include_directories(cf2 PRIVATE "${APP_DIR}/src")
