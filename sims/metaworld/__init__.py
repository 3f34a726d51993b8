"""The Meta-World suite: any Meta-World v3 task, driven by its own mocap (``metaworld:``,
``mocap``) or with its Sawyer torque-driven by the project's QP tracker
(``metaworld-torque:``, ``torque``). Needs the optional extra ``.[metaworld]``."""
