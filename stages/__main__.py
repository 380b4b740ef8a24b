# `_signal`, not `signal`: importing signal imports enum, long enough for a stop to land in it
import _signal

from harvestnet.stages import stop_before_up

_signal.signal(_signal.SIGINT, stop_before_up)  # main() installs the stage's own once it is built
_signal.signal(_signal.SIGTERM, stop_before_up)

import logging  # noqa: E402 (after the handlers: the imports take long)
import os  # noqa: E402
import sys  # noqa: E402

from harvestnet.stages.base import main  # noqa: E402

code = main()
# The stage has closed its files and its session (which sends what it still held). Finalizing the
# interpreter with torch loaded takes ~0.4 s more, and the launcher stops the stages one by one.
logging.shutdown()
sys.stdout.flush()
sys.stderr.flush()
os._exit(code)
