<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>dlgpd_common</name>
  <version>0.1.0</version>
  <description>Small shared helpers of the DLGPD nodes (parameter declaration from dataclasses).</description>
  <maintainer email="dlgpd-dev@example.com">DLGPD developers</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
