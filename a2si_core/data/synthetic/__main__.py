"""``python -m a2si_core.data.synthetic``: the same as ``a2si-synth``."""
import sys

from a2si_core.data.synthetic import main

sys.exit(main())
