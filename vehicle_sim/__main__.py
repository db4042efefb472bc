"""`python -m vehicle_sim`: the vehicle simulator process (same flags as `stmpc vehicle`)."""

import sys

from stmpc.processes import vehicle_module_main

sys.exit(vehicle_module_main())
