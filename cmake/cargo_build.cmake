# The build step of cmake/cargo.cmake, run as `cmake -D... -P` at build
# time: CARGO, PROFILE, MANIFEST, DEFAULT_TARGET_DIR, COPY_TO (folders
# separated by |).
cmake_minimum_required(VERSION 3.14)

# cargo runs in the real folder of Cargo.toml, where it reads
# .cargo/config.toml (ROSRUST_MSG_PATH: the vendored messages); a
# workspace that links a checkout in builds the checkout's own cargo
# package, so the two share what cargo has built.
get_filename_component(manifest "${MANIFEST}" REALPATH)
get_filename_component(root "${manifest}" DIRECTORY)

if(DEFINED ENV{CARGO_TARGET_DIR} AND NOT "$ENV{CARGO_TARGET_DIR}" STREQUAL "")
  set(target_dir "$ENV{CARGO_TARGET_DIR}")
else()
  set(target_dir "${DEFAULT_TARGET_DIR}")
endif()
if(PROFILE STREQUAL "dev")
  set(profile_dir debug)
else()
  set(profile_dir "${PROFILE}")
endif()

# The environment a sourced workspace adds is removed for cargo:
# rosrust_msg generates types from every .msg under CMAKE_PREFIX_PATH and
# ROS_PACKAGE_PATH (all of Debian's message packages, rebuilt whenever the
# workspace changes), and pkg-config's search path would rebuild the opencv
# bindings. cargo then sees what `make build` sees.
unset(ENV{CMAKE_PREFIX_PATH})
unset(ENV{ROS_PACKAGE_PATH})
unset(ENV{PKG_CONFIG_PATH})
set(ENV{CARGO_TARGET_DIR} "${target_dir}")

execute_process(
  COMMAND "${CARGO}" build --locked --profile "${PROFILE}" --manifest-path "${manifest}"
    --bin ibvs_node --bin plant_node --bin deep_ibvs
  WORKING_DIRECTORY "${root}"
  RESULT_VARIABLE status)
if(NOT status EQUAL 0)
  message(FATAL_ERROR "deep_ibvs: cargo build --profile ${PROFILE} failed (${status}); target dir ${target_dir}")
endif()

string(REPLACE "|" ";" copy_to "${COPY_TO}")
# Hard links where the file system allows (a dev build's binaries are
# 200 MB each), else copies. cargo replaces its output files rather than
# writing into them, so a link keeps the build it was made from, as a
# copy would.
foreach(folder IN LISTS copy_to)
  file(MAKE_DIRECTORY "${folder}")
  foreach(name deep_ibvs ibvs_node plant_node)
    file(REMOVE "${folder}/${name}")
    file(CREATE_LINK "${target_dir}/${profile_dir}/${name}" "${folder}/${name}" COPY_ON_ERROR)
  endforeach()
endforeach()
