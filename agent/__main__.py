"""``python -m agent``: see agent/process.py."""
import sys

try:
    from agent.process import main
except ModuleNotFoundError as exc:  # one line, not a traceback
    print(f"python -m agent: missing dependency '{exc.name}': install the package with `pip install -e .`",
          file=sys.stderr)
    sys.exit(2)

sys.exit(main())
