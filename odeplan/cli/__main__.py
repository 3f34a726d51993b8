"""``python -m odeplan.cli`` (as ``torchrun … -m odeplan.cli train`` runs it)."""

import sys

from odeplan.cli import main

sys.exit(main())
