<?xml version="1.0" encoding="UTF-8" ?>
<!-- The recorder's participant (t2s_tools.nodes.recorder_node): UDP bound to the loopback
     interface only, no shared memory. A reader that is not scheduled for a while must get the
     writers' re-sends once it runs again; over shared memory it was seen not to
     (docs/safety.md). -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>t2s_loopback_udp</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="t2s_host_only_udp" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>t2s_loopback_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
