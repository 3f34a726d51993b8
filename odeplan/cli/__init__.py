"""The ``odeplan`` command line: argument types (``args``), the commands (``commands``,
``bench``) and the parser (``parser``).

This is the one part of ``odeplan`` that may import ``sims`` and
``controllers``, and it does so inside the commands that need them.
"""

from odeplan.cli.parser import build_parser, main

__all__ = ["build_parser", "main"]
