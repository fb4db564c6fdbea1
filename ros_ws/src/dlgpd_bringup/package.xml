<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>dlgpd_bringup</name>
  <version>0.1.0</version>
  <description>Graph launcher, graph configurations and the dlgpd command-line interface.</description>
  <maintainer email="dlgpd-dev@example.com">DLGPD developers</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>dlgpd_interfaces</exec_depend>
  <exec_depend>dlgpd_common</exec_depend>
  <exec_depend>sim_bridge</exec_depend>
  <exec_depend>planner</exec_depend>
  <exec_depend>recording</exec_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
