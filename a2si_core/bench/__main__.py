"""``python -m a2si_core.bench``: the same as ``a2si-bench`` (and how each case runs)."""
import sys

from a2si_core.bench import main

sys.exit(main())
