# Builds ibvs_node, plant_node and deep_ibvs with cargo on every build
# (cargo decides what is stale) and copies them into the devel space and
# this package's build folder. Sets ${PROJECT_NAME}_BINARIES, the copies in
# the build folder, for install().
#
# Options (cmake -D..., catkin_make -D..., catkin config --cmake-args -D...):
#   deep_ibvs_CARGO_PROFILE  release (default) or dev: cargo's profile.
#   deep_ibvs_CARGO          the cargo executable (default: cargo on PATH).
# cargo's target dir is $CARGO_TARGET_DIR when set at build time (as for
# cargo itself), else a folder of this package's build space. Not the
# source's .target: rosrun finds an executable by searching the whole
# package folder, dot-folders included, so a second ibvs_node there would
# make it ask which one to run.

find_program(${PROJECT_NAME}_CARGO cargo)
if(NOT ${PROJECT_NAME}_CARGO)
  message(FATAL_ERROR "${PROJECT_NAME}: cargo not found on PATH (install a Rust toolchain with rustup, or pass -D${PROJECT_NAME}_CARGO=/path/to/cargo)")
endif()

set(${PROJECT_NAME}_CARGO_PROFILE release CACHE STRING "cargo profile of the nodes: release or dev")
if(NOT "${${PROJECT_NAME}_CARGO_PROFILE}" MATCHES "^[A-Za-z0-9_-]+$")
  message(FATAL_ERROR "${PROJECT_NAME}: ${PROJECT_NAME}_CARGO_PROFILE '${${PROJECT_NAME}_CARGO_PROFILE}' is not a cargo profile name")
endif()

set(${PROJECT_NAME}_BINARY_FOLDER ${CMAKE_CURRENT_BINARY_DIR}/cargo_bin)
set(${PROJECT_NAME}_BINARIES
  ${${PROJECT_NAME}_BINARY_FOLDER}/${PROJECT_NAME}
  ${${PROJECT_NAME}_BINARY_FOLDER}/ibvs_node
  ${${PROJECT_NAME}_BINARY_FOLDER}/plant_node)
# Never written: the cargo step runs on every build.
set(${PROJECT_NAME}_CARGO_STAMP ${CMAKE_CURRENT_BINARY_DIR}/cargo_always_runs)
set_source_files_properties(${${PROJECT_NAME}_CARGO_STAMP} PROPERTIES SYMBOLIC TRUE)

add_custom_command(
  OUTPUT ${${PROJECT_NAME}_BINARIES} ${${PROJECT_NAME}_CARGO_STAMP}
  COMMAND ${CMAKE_COMMAND}
    -DCARGO=${${PROJECT_NAME}_CARGO}
    -DPROFILE=${${PROJECT_NAME}_CARGO_PROFILE}
    -DMANIFEST=${CMAKE_CURRENT_SOURCE_DIR}/Cargo.toml
    -DDEFAULT_TARGET_DIR=${CMAKE_CURRENT_BINARY_DIR}/cargo
    -DCOPY_TO=${${PROJECT_NAME}_BINARY_FOLDER}|${CATKIN_DEVEL_PREFIX}/${CATKIN_PACKAGE_BIN_DESTINATION}
    -P ${CMAKE_CURRENT_SOURCE_DIR}/cmake/cargo_build.cmake
  COMMENT "${PROJECT_NAME}: cargo build --profile ${${PROJECT_NAME}_CARGO_PROFILE} (ibvs_node, plant_node, ${PROJECT_NAME})"
  VERBATIM)
add_custom_target(${PROJECT_NAME}_cargo ALL DEPENDS ${${PROJECT_NAME}_BINARIES} ${${PROJECT_NAME}_CARGO_STAMP})
