"""The research commands, the paper's side of the ground station:

- ``train``: dataset + learned tracking penalty g_hat (``groundstation train``);
- ``trust``: the checkpoint's trust radius R on validation sets, by the true closed-loop cost;
- ``evaluate``: the paper's evaluation, one module per experiment (``quadrotor``, ``replan``,
  ``unicycle``), its figures and README (``report``) and the command (``command``);
- ``scoring``: what trust and evaluate share (the policies by key, the planning config of a
  mission, drawing held-out sets, planning and scoring them by rollouts);
- ``flight_data``: flight folders as training samples (``groundstation dataset``).

May import everything below it: ``planner``, ``storage``, ``flight``, ``postflight``,
``recording``, ``exit_codes``. Nothing imports ``research`` but the CLI.
"""
