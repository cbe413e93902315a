<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile of the hyst_adaptive stack (docs/node_stack.md, "DDS settings").

  A reliable writer re-sends a sample its reader missed only after that reader answers one of the
  writer's heartbeats. Fast DDS sends them every 3 s by default. On a loaded machine a reader that
  is starved of CPU for a moment misses samples, and every later sample from that writer then
  waits for the repair: a recorder received nothing from five publishers for 2.4 s of a lockstep
  run, and a fault event never reached it before Ctrl-C. With a heartbeat every 100 ms a missed
  sample is repaired within about 0.1 s.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <data_writer profile_name="hyst_adaptive_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod>
        <sec>0</sec>
        <nanosec>100000000</nanosec>
      </heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
