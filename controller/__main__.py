"""`python -m controller`: the controller process (same flags as `stmpc controller`)."""

import sys

from stmpc.processes import controller_module_main

sys.exit(controller_module_main())
