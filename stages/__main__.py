import logging
import os
import sys

try:
    from harvestnet.stages.base import main

    code = main()
except KeyboardInterrupt:  # a stop that came while the stage was still loading (importing torch)
    logging.getLogger().info("stopping: SIGINT, before it was up")
    code = 0
# The stage has closed its files and its session (which sends what it still held). Finalizing the
# interpreter with torch loaded takes ~0.4 s more, and the launcher stops the stages one by one.
logging.shutdown()
sys.stdout.flush()
sys.stderr.flush()
os._exit(code)
