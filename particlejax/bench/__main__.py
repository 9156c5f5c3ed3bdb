"""`python -m particlejax.bench`: see `particlejax.bench.main`."""

import sys

from . import main

sys.exit(main())
