"""``python -m plant``: see plant/process.py."""
import sys

try:
    from plant.process import main
except ModuleNotFoundError as exc:  # one line, not a traceback
    print(f"python -m plant: missing dependency '{exc.name}': install the package with `pip install -e .`",
          file=sys.stderr)
    sys.exit(2)

sys.exit(main())
