"""Files that outlive a process: learned-penalty checkpoints, datasets and fidelity reports
(``penalty_io``).

May import: ``planner`` (the penalty's types), ``exit_codes``. Nothing else of the project.
"""
