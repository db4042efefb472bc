"""stmpc.bench: one module per benchmark, one `stmpc bench NAME` subcommand each (stmpc.bench.cli).

Application layer: may import everything below it; benches print figures and never assert.
"""
