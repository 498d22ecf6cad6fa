"""``python -m orchestrator`` is the ``zflock`` command."""
import sys

from orchestrator.cli import main

sys.exit(main())
