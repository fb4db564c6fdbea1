cmake_minimum_required(VERSION 3.16)
project(dlgpd_interfaces)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(builtin_interfaces REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/StepInfo.msg"
  "msg/Latent.msg"
  "msg/SparseLabel.msg"
  "msg/PlanInfo.msg"
  "msg/EvidenceInfo.msg"
  "msg/GPMeans.msg"
  "msg/DynamicsSnapshot.msg"
  "srv/SwapEvidence.srv"
  "srv/ResetEpisode.srv"
  DEPENDENCIES std_msgs builtin_interfaces
)

# Install the .msg/.srv text so offline tools (bag writer/reader) can embed the definitions.
install(DIRECTORY msg srv DESTINATION share/${PROJECT_NAME})
ament_export_dependencies(rosidl_default_runtime)
ament_package()
