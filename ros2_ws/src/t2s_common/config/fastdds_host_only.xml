<?xml version="1.0" encoding="UTF-8" ?>
<!-- The stack's Fast DDS participants (t2s_tools.stack.processes.ros_env, run_stack.py):

     * UDP bound to the loopback interface only. With ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
       alone a participant announces itself on this host only, but still accepts a participant of
       another host that sends its announcements to this host's address (docs/safety.md).
     * Shared memory between this host's processes. A writer that opens a reader's port checks
       that the port's listeners answer within the port's healthy_check_timeout_ms; if they do
       not, it removes the port and creates its own under the same name. With Fast DDS's 1 s, a
       writer did that to a live node not scheduled for a second under two busy loops: the node
       kept listening on the removed port, deaf to every writer that opened the name after (a
       lockstep batch hung, "NOT Healthy ... Removed" in T2S_FASTDDS_LOG=warning). 10 s keeps a
       live node's port; the price is that a crashed node's port is found dead after 10 s. Until
       then a node that takes the crashed node's port number would lose its port to those writers,
       so the stack keeps such numbers reserved for 12 s (t2s_tools.stack.processes.DeadPorts) and
       removes the dead ports after (clean_stale_shm). A writer's segment of 4 MB holds a few seconds of the
       stack's messages for a reader that lags instead of invalidating them (Fast DDS: 512 kB).
       The recorder's own profile, fastdds_recorder.xml, sizes its port for a longer stall.
     * Discovery announcements every 250 ms (Fast DDS: 3 s). A participant that starts learns of
       most others only from their periodic announcements: a batch's recorder, a new process per
       episode, matched the last node 3 s after it started, and every episode's step 0 waits for
       the recorder's subscriptions (docs/performance.md, "Start-up and the time between
       episodes"). A dead participant is still found after its lease of 20 s. -->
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
        <segment_size>4194304</segment_size>
        <healthy_check_timeout_ms>10000</healthy_check_timeout_ms>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="t2s_host_only" is_default_profile="true">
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
         monitor) still needs once 400 - 1.5 s of a fast lockstep episode - are pending.
         A reliable writer learns that its last samples arrived from the acknowledgement its next
         heartbeat asks for; with Fast DDS's period of 3 s every node's deactivate (which waits
         for those acknowledgements, t2s_common.ros.managed.flush_publishers) waited for it, up
         to 3 s. The element names are those of Fast DDS 2.x: a name it does not know drops the
         whole file, with an XMLPARSER error on stderr (tests/test_transport_history.py). -->
    <data_writer profile_name="t2s_writer" is_default_profile="true">
      <topic>
        <resourceLimitsQos>
          <max_samples>5000</max_samples>
          <max_instances>1</max_instances>
          <max_samples_per_instance>5000</max_samples_per_instance>
        </resourceLimitsQos>
      </topic>
      <times>
        <heartbeatPeriod><sec>0</sec><nanosec>50000000</nanosec></heartbeatPeriod>
      </times>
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
