"""Benchmarks: the foundation (tracker, simulation, experts; ``foundation``) and the suite
benchmark of planner, behaviour cloning and expert over a suite's tasks (``suite``)."""
