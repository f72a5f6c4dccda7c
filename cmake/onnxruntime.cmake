# ONNX Runtime, which ibvs_node's CNN loads at run time (ort's load-dynamic:
# ORT_DYLIB_PATH, else the build checkout's .venv, else the loader's search
# path, see src/perception/cnn.rs). The library of the onnxruntime wheel
# that scripts/setup.sh puts in .venv goes into the devel and the install
# space's lib/, which a sourced workspace puts on LD_LIBRARY_PATH: the
# install space then runs without the source checkout.
#
# Option: -D${PROJECT_NAME}_ORT_LIBRARY=/path/to/libonnxruntime.so.1.31.1

set(${PROJECT_NAME}_ORT_NAME libonnxruntime.so.1.31.1)
# Empty: looked for in .venv, again at every build (CONFIGURE_DEPENDS), so
# a .venv that scripts/setup.sh makes after the first build is found.
set(${PROJECT_NAME}_ORT_LIBRARY "" CACHE FILEPATH "ONNX Runtime shared library shipped with the nodes (empty: the package's .venv)")
get_filename_component(${PROJECT_NAME}_CARGO_ROOT "${CMAKE_CURRENT_SOURCE_DIR}/Cargo.toml" REALPATH)
get_filename_component(${PROJECT_NAME}_CARGO_ROOT "${${PROJECT_NAME}_CARGO_ROOT}" DIRECTORY)
set(${PROJECT_NAME}_ORT "${${PROJECT_NAME}_ORT_LIBRARY}")
if(NOT ${PROJECT_NAME}_ORT)
  file(GLOB ${PROJECT_NAME}_ORT_FOUND CONFIGURE_DEPENDS
    "${${PROJECT_NAME}_CARGO_ROOT}/.venv/lib/python3*/site-packages/onnxruntime/capi/${${PROJECT_NAME}_ORT_NAME}")
  list(SORT ${PROJECT_NAME}_ORT_FOUND)
  list(LENGTH ${PROJECT_NAME}_ORT_FOUND ${PROJECT_NAME}_ORT_COUNT)
  if(${PROJECT_NAME}_ORT_COUNT GREATER 0)
    list(GET ${PROJECT_NAME}_ORT_FOUND 0 ${PROJECT_NAME}_ORT)
  endif()
endif()

if(${PROJECT_NAME}_ORT)
  file(COPY "${${PROJECT_NAME}_ORT}" DESTINATION "${CATKIN_DEVEL_PREFIX}/${CATKIN_GLOBAL_LIB_DESTINATION}")
  install(FILES "${${PROJECT_NAME}_ORT}" DESTINATION ${CATKIN_GLOBAL_LIB_DESTINATION})
else()
  message(WARNING "${PROJECT_NAME}: no ${${PROJECT_NAME}_ORT_NAME} under ${${PROJECT_NAME}_CARGO_ROOT}/.venv: "
    "run scripts/setup.sh in the package (or pass -D${PROJECT_NAME}_ORT_LIBRARY=...), "
    "else ibvs_node's CNN needs ORT_DYLIB_PATH at run time")
endif()
