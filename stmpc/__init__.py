"""stmpc: the application: CLI, demo, in-process simulation, benchmarks (and fleet, bridges).

Layer 5, the top: may import every layer below; nothing imports it.
"""

__all__ = ["__version__"]
__version__ = "0.1.0"
