"""``python -m zflock.store RUN_DIR ...``: convert older run directories."""
import sys

from zflock.store.legacy import main

sys.exit(main())
