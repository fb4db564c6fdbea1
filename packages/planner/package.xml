<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>planner</name>
  <version>0.1.0</version>
  <description>Planners (random, zero; CEM and iLQR later) publishing effort commands.</description>
  <maintainer email="dlgpd-dev@example.com">DLGPD developers</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>dlgpd_interfaces</exec_depend>
  <exec_depend>dlgpd_common</exec_depend>
  <exec_depend>gp_dynamics</exec_depend>
  <exec_depend>latent_encoder</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
