<?xml version="1.0"?>
<!-- The project's private MAVLink dialect: development.xml (common plus CURRENT_MODE, which PX4 sends) plus messages that carries the full
     14-value reference (with jerk) to sim_link. It ACCOMPANIES SET_POSITION_TARGET_LOCAL_NED (84),
     never replaces it: PX4 ignores it (unknown id), sim_link's onboard controller uses the jerk as
     body-rate feed-forward. Generated with pymavlink's mavgen by groundstation.wire. -->
<mavlink>
  <include>development.xml</include>
  <dialect>0</dialect>
  <messages>
    <message id="52500" name="GS_SETPOINT_JERK">
      <description>Jerk and plan time of the setpoint sent in the SET_POSITION_TARGET_LOCAL_NED with the same seq. Local NED frame, like message 84.</description>
      <field type="uint32_t" name="time_boot_ms" units="ms">Sender's timestamp (ms since its start).</field>
      <field type="uint32_t" name="seq">Sequence number of the setpoint this message accompanies.</field>
      <field type="float" name="plan_time" units="s">Time along the plan of this setpoint.</field>
      <field type="float" name="jx" units="m/s/s/s">Jerk North.</field>
      <field type="float" name="jy" units="m/s/s/s">Jerk East.</field>
      <field type="float" name="jz" units="m/s/s/s">Jerk Down.</field>
      <field type="uint8_t" name="target_system">System ID.</field>
      <field type="uint8_t" name="target_component">Component ID.</field>
    </message>
    <message id="52501" name="GS_SETPOINT_SEQ">
      <description>Sequence number and plan time of a SET_POSITION_TARGET_LOCAL_NED, so that the receiver can count skipped setpoints and measure their timing.</description>
      <field type="uint32_t" name="time_boot_ms" units="ms">Sender's timestamp.</field>
      <field type="uint32_t" name="seq">Sequence number.</field>
      <field type="float" name="plan_time" units="s">Time along the plan.</field>
      <field type="uint8_t" name="target_system">System ID.</field>
      <field type="uint8_t" name="target_component">Component ID.</field>
    </message>
  </messages>
</mavlink>
