"""`python -m harvestnet.tools.bench`: harvestnet-bench, as the console script runs it."""

import sys

from harvestnet.tools.bench.cli import main

sys.exit(main())
