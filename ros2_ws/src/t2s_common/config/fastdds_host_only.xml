<?xml version="1.0" encoding="UTF-8" ?>
<!-- The stack's Fast DDS participants (t2s_tools.stack.processes.ros_env): UDP bound to the
     loopback interface only, plus shared memory between the processes of this host. With the
     stack's ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST a participant announces itself on the host
     only; without this profile it would still accept a participant of another host that sends
     its announcements to this host's address (docs/safety.md). -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>t2s_loopback_udp</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>t2s_shm</transport_id>
      <type>SHM</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="t2s_host_only" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>t2s_loopback_udp</transport_id>
        <transport_id>t2s_shm</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
