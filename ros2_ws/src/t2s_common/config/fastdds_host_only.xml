<?xml version="1.0" encoding="UTF-8" ?>
<!-- The stack's Fast DDS participants (t2s_tools.stack.processes.ros_env, run_stack.py):

     * UDP bound to the loopback interface only. With ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
       alone a participant announces itself on this host only, but still accepts a participant of
       another host that sends its announcements to this host's address (docs/safety.md).
     * Shared memory between this host's processes, sized so that a reader that is not scheduled
       for a while (a loaded machine, a recorder stopped with SIGSTOP) loses nothing: a writer
       process's segment and a reader's port hold a whole episode of the stack's topics, and the
       port's health check (default: 1 s without the listener running marks the port broken, and
       nothing sent to it after that arrives) waits a minute. -->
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
      <segment_size>33554432</segment_size>
      <port_queue_capacity>16384</port_queue_capacity>
      <healthy_check_timeout_ms>60000</healthy_check_timeout_ms>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="t2s_host_only" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>t2s_shm</transport_id>
        <transport_id>t2s_loopback_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
