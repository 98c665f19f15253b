"""Registered experiments: ``nmpc-compare run NAME`` looks NAME up here.

Each entry maps a name to a module that defines a module-level ``study`` or a
``make_study()`` function returning a ``nmpc_compare.study.Study``.
"""

#: Marks this package as nmpc-compare's own (interface.builtin_package checks it).
NMPC_COMPARE_BUILTIN = True

EXPERIMENTS = {
    "robot-wall": "experiments.robot_wall",
    "robot-wall-no-trough": "experiments.robot_wall_no_trough",
}
