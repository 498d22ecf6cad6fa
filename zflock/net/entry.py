"""``python -m agent|plant|leader``: import the role's process module and run it, turning a
missing dependency into one line instead of a traceback (this module imports nothing that
could be missing)."""
import importlib
import sys


def run_role_module(role: str) -> None:
    try:
        module = importlib.import_module(f"{role}.process")
    except ModuleNotFoundError as exc:
        print(f"python -m {role}: missing dependency '{exc.name}': install the package with `pip install -e .`",
              file=sys.stderr)
        sys.exit(2)
    sys.exit(module.main())
