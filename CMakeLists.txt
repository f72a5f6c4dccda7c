# deep_ibvs in a catkin workspace (catkin_make, catkin_make_isolated,
# catkin build). cargo stays the one build of the Rust nodes: this file only
# calls it (cmake/cargo.cmake), copies the three binaries where rosrun and
# roslaunch look for them (the devel space's lib/deep_ibvs), and generates
# deep_ibvs/ServoState for Python and C++ (genpy, gencpp) so that rostopic,
# rosmsg, rqt_plot and a user's own rospy or roscpp nodes read the servo's
# state. Outside a workspace `make build` runs the same cargo build.
cmake_minimum_required(VERSION 3.0.2)
project(deep_ibvs)

find_package(catkin REQUIRED COMPONENTS geometry_msgs message_generation std_msgs)

# The package's own message lives beside the vendored third-party
# definitions, where rosrust_msg reads it (msg/<package>/msg/<Name>.msg):
# one file feeds both the Rust types and genpy/gencpp, so their md5sums
# cannot drift apart.
add_message_files(DIRECTORY msg/${PROJECT_NAME}/msg FILES ServoState.msg NOINSTALL)
generate_messages(DEPENDENCIES geometry_msgs std_msgs)

catkin_package(CATKIN_DEPENDS geometry_msgs message_runtime std_msgs)

# rosmsg reads <package>/msg/ServoState.msg from the package's share
# folders: the devel and the install space each get it there
# (add_message_files would install it under msg/deep_ibvs/msg/).
file(COPY msg/${PROJECT_NAME}/msg/ServoState.msg
  DESTINATION ${CATKIN_DEVEL_PREFIX}/${CATKIN_PACKAGE_SHARE_DESTINATION}/msg)
install(FILES msg/${PROJECT_NAME}/msg/ServoState.msg DESTINATION ${CATKIN_PACKAGE_SHARE_DESTINATION}/msg)

include(cmake/cargo.cmake)
include(cmake/onnxruntime.cmake)

install(PROGRAMS ${${PROJECT_NAME}_BINARIES} DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
install(DIRECTORY config launch DESTINATION ${CATKIN_PACKAGE_SHARE_DESTINATION})
install(FILES
  models/README.md
  models/corners.onnx
  models/corners.training_report.json
  models/target.dae
  models/target_print.png
  DESTINATION ${CATKIN_PACKAGE_SHARE_DESTINATION}/models)
