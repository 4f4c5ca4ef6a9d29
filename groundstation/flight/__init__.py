"""One flight, from a YAML file to a vehicle disarmed on the ground.

- ``mission_config``: YAML -> one validated, frozen ``Mission`` (the only module that reads YAML);
- ``planning``: Mission -> Plan (take-off, mission windows, landing), its feasibility check and
  the penalty it needs (``plan_mission``, ``plan_for_vehicle``);
- ``phases``: the ``Phase`` names, the ``Journal`` of transitions and events, the mission's
  outcome (``MissionResult``, ``MissionFailure``);
- ``runner``: ``MissionRunner``, one method per phase, CONNECT -> CHECK -> PLAN -> CONFIRM -> PIN ->
  PRESTREAM -> ARM -> OFFBOARD -> TAKEOFF/MISSION/LAND -> LANDING -> DONE;
- ``recovery``: the safe-state path (hold, land and wait, disarm, hand over to the pilot);
- ``streamer``: 100 Hz setpoints on absolute deadlines, its own thread;
- ``safety``: the watchdogs (heartbeat, odometry, estimator reset, geofence, mode);
- ``live_plan``: the plan the streamer flies and the arithmetic of splicing a re-solved window in;
- ``replanner``: in-flight receding-horizon replanning: when a window is re-solved, whether it is
  spliced;
- ``replan_worker``: the planning process (spawned, niced) that does the re-solve's computing;
- ``cpu_meter``: the ground station's CPU per thread and the planning process's, per flight minute;
- ``console``: the operator's lines and the 2 Hz status line;
- ``rehearsal``: sim_link started as a separate process on ephemeral ports, then the same flight.

May import: ``planner``, ``groundstation.wire``, ``vehicle``, ``storage``, ``exit_codes``. Never
``recording`` (the CLI hands the runner a recorder), ``postflight``, ``research`` or ``sim_link``
(pyproject.toml's import contracts).
"""
