<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>preterm_lung_sim</name>
  <version>0.1.0</version>
  <description>ROS 2 virtual patient simulating preterm infant lung mechanics (patient, CPAP controller, recorder and replay nodes, batch CLI).</description>
  <maintainer email="dev@example.com">preterm-lung-sim developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>preterm_lung_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <!-- compiled integrator (numba), recordings (mcap, zstd/lz4 chunks), plots, progress -->
  <exec_depend>python3-numba</exec_depend>
  <exec_depend>python3-mcap-pip</exec_depend>
  <exec_depend>python3-mcap-ros2-support-pip</exec_depend>
  <exec_depend>python3-zstandard</exec_depend>
  <exec_depend>python3-lz4</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <!-- virtual cohorts: Dask distributed, Parquet results, Sobol indices -->
  <exec_depend>python3-dask</exec_depend>
  <exec_depend>python3-distributed</exec_depend>
  <exec_depend>python3-pandas</exec_depend>
  <exec_depend>python3-pyarrow-pip</exec_depend>
  <exec_depend>python3-salib-pip</exec_depend>
  <exec_depend>python3-statsmodels</exec_depend>
  <!-- preterm-lung fit FILE.edf: EDF/BDF reader (pyedflib, numpy only) -->
  <exec_depend>python3-pyedflib-pip</exec_depend>
  <!-- the bedside view (preterm-lung monitor): HTTP + WebSocket page server, Foxglove relay -->
  <exec_depend>python3-websockets</exec_depend>
  <exec_depend>python3-foxglove-sdk-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
