# The type checker's view of the compiled extension (_codec.pyx, built by setup.py): it has
# no annotations of its own, so every name it exports is Any here (the Python forms beside it
# are the typed reference, and tests/test_kernels.py holds the two together).
from typing import Any

def __getattr__(name: str) -> Any: ...
