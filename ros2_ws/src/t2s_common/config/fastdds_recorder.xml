<?xml version="1.0" encoding="UTF-8" ?>
<!-- The recorder's Fast DDS participant (t2s_tools.nodes.recorder_node), in place of the stack's
     fastdds_host_only.xml:

     * UDP bound to the loopback interface only. With ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
       alone a participant announces itself on this host only, but still accepts a participant of
       another host that sends its announcements to this host's address (docs/safety.md).
     * Shared memory whose receiving port holds a whole episode of the stack's topics and whose
       health check waits a minute: by default, writers declare a port broken when its listener
       has not run for 1 s (a loaded machine, a recorder stopped with SIGSTOP), and nothing sent to
       it after that arrives. The check exists to find a crashed reader's port: only the recorder,
       which must survive a stall, waits longer; a restarted node keeps the quick check.
     * Discovery announcements every 250 ms, as in fastdds_host_only.xml (which says why). -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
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
    <participant profile_name="t2s_recorder" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>t2s_shm</transport_id>
          <transport_id>t2s_loopback_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
        <builtin>
          <discovery_config>
            <leaseAnnouncement><sec>0</sec><nanosec>250000000</nanosec></leaseAnnouncement>
          </discovery_config>
        </builtin>
      </rtps>
    </participant>
    <!-- Every writer and reader keeps as many samples as its history depth asks (the stack's
         streams: 5,000, t2s_common.ros.qos.STREAM_DEPTH). Fast DDS's default resource limit of 400
         samples per instance otherwise caps a deeper KEEP_LAST history at 400 (its RTPS_QOS_CHECK
         warning), and a writer would drop the oldest sample a lagging reader (the recorder, the
         monitor) still needs once 400 - 1.5 s of a fast lockstep episode - are pending. -->
    <data_writer profile_name="t2s_writer" is_default_profile="true">
      <topic>
        <resourceLimitsQos>
          <max_samples>5000</max_samples>
          <max_instances>1</max_instances>
          <max_samples_per_instance>5000</max_samples_per_instance>
        </resourceLimitsQos>
      </topic>
    </data_writer>
    <data_reader profile_name="t2s_reader" is_default_profile="true">
      <topic>
        <resourceLimitsQos>
          <max_samples>5000</max_samples>
          <max_instances>1</max_instances>
          <max_samples_per_instance>5000</max_samples_per_instance>
        </resourceLimitsQos>
      </topic>
    </data_reader>
  </profiles>
  <!-- Fast DDS's own log lines (its warnings and errors; T2S_FASTDDS_LOG) go to stderr, so
       that a tool's stdout carries only the tool's lines (run_stack.py --json: one JSON line per
       episode). Its default consumer writes them to stdout. -->
  <log>
    <use_default>FALSE</use_default>
    <consumer>
      <class>StdoutErrConsumer</class>
      <property><name>stderr_threshold</name><value>Log::Kind::Info</value></property>
    </consumer>
  </log>
</dds>
