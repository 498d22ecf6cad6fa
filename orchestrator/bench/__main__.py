"""``python -m orchestrator.bench``: the benchmark (``zflock bench``) and its in-process child."""
import sys

from orchestrator.bench import main

sys.exit(main())
