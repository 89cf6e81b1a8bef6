<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile of every ECLIPS run (eclips_common.isolation sets FASTRTPS_DEFAULT_PROFILES_FILE).

  Participant: a 2 s lease instead of 20 s. A SIGKILLed node stays matched until its
  lease expires, and the reliable publishers feeding it were seen to block for 3 s to
  over 40 s meanwhile (a killed WFS stalled the telescope); with 2 s the loop and a
  restarted node go on at once.

  Writers: a 10 ms heartbeat instead of 3 s. A reliable sample lost on the way (the
  shared-memory transport drops one when a reader's buffer is full) is repaired only at
  the writer's next heartbeat: in lockstep, where the loop waits for every frame, 23
  stalls of 0.6-2.9 s took 70 % of one run's wall time; with 10 ms no stall over 0.1 s
  was left (71 -> 265 frames/s, every node a process). The ROS QoS of each endpoint
  (reliability, history, depth) still comes from the node. -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <participant profile_name="eclips_participant" is_default_profile="true">
      <rtps><builtin><discovery_config>
        <leaseDuration><sec>2</sec></leaseDuration>
        <leaseAnnouncement><nanosec>500000000</nanosec></leaseAnnouncement>
      </discovery_config></builtin></rtps>
    </participant>
    <data_writer profile_name="eclips_writer" is_default_profile="true">
      <times>
        <heartbeatPeriod><sec>0</sec><nanosec>10000000</nanosec></heartbeatPeriod>
      </times>
    </data_writer>
  </profiles>
</dds>
