"""Generated MAVLink 2 dialect for stmpc: do not edit, run ``python -m protocol.generate``."""

GENERATED_WITH = "2.4.50"  # pymavlink version whose mavgen wrote stmpc.py
