"""stmpc: shared pieces of the self-triggered NMPC system (scenario, kinematics, CLI)."""

__all__ = ["__version__"]
__version__ = "0.1.0"
