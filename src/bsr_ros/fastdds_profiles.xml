<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile of the BSR node processes (bsr_ros.qos.apply_dds_profile points
  FASTRTPS_DEFAULT_PROFILES_FILE here unless the caller set it). The ROS QoS of each topic
  (reliability, durability, history, depth) still comes from the code (bsr_ros.qos); this
  file changes one writer timing only.

  nackSupressionDuration: a reliable writer ignores a reader's NACK of a sample for this long
  after sending it (Fast DDS default 0 s). With 0 s every publication to another process
  re-arms the writer's suppression timer, which wakes the participant's event thread once per
  sample and reader. 40 ms, below the 50 ms control period, re-arms it at most once per
  40 ms; a lost sample is still re-sent at the first NACK after that, as before at 20 Hz.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <data_writer profile_name="bsr_default_writer" is_default_profile="true">
      <times>
        <nackSupressionDuration>
          <sec>0</sec>
          <nanosec>40000000</nanosec>
        </nackSupressionDuration>
      </times>
    </data_writer>
  </profiles>
</dds>
