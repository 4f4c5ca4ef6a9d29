"""After the flight, from the log: reading a flight folder into arrays (``flight_log``), the
vehicle clock aligned to the ground station's (``timealign``), the figures of the flight, the
tracking cost per window first (``analysis``), their plots (``plots``) and report with the
``groundstation analyze`` command (``report``), and opening the recording in Rerun (``review``).
Flight folders as training data are research's (``groundstation.research.flight_data``).

May import: ``planner``, ``groundstation.wire``, ``storage``, ``recording``, ``flight`` (the
mission config and the mission frame), ``exit_codes``. Never ``research`` or ``vehicle``.
Within the room: flight_log -> timealign; analysis -> flight_log, timealign; plots -> analysis;
report -> analysis, plots, flight_log.
"""
