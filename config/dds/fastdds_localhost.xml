<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile that keeps all preterm-lung-sim DDS traffic on this machine:
  only a shared-memory transport and a UDPv4 transport bound to 127.0.0.1
  (builtin transports disabled).

  NOT enabled by default: scripts/ros_env.sh relies on
  ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST instead.  To use it as well:

    export FASTRTPS_DEFAULT_PROFILES_FILE="$PWD/config/dds/fastdds_localhost.xml"
    # (Fast DDS >= 3 also reads FASTDDS_DEFAULT_PROFILES_FILE)

  Installed to share/preterm_lung_sim/config/dds/ by colcon.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>preterm_shm</transport_id>
      <type>SHM</type>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>preterm_udp_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>

  <participant profile_name="preterm_localhost_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>preterm_shm</transport_id>
        <transport_id>preterm_udp_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
