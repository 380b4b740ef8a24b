"""stages"""

import os
import sys

SIGNAL_NAMES = {2: "SIGINT", 15: "SIGTERM"}


def stop_before_up(signum: int, _frame=None) -> None:
    """A stop that comes while a stage still loads (imports torch, builds pydantic's schemas) or
    runs setup() ends the process here, exit 0: it has nothing to hand on yet. A KeyboardInterrupt
    raised inside an import may surface as another error (pydantic-core wraps it in a SchemaError)
    and print a traceback, so none is raised; and nothing is imported here, as the signal may land
    in the middle of an import."""
    logging = sys.modules.get("logging")
    if logging is not None:
        logging.getLogger().info("stopping: %s, before it was up", SIGNAL_NAMES.get(signum, signum))
        logging.shutdown()
    os._exit(0)
