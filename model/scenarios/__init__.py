"""Preset scenario files (``seed.toml`` ...), loaded by name with
:func:`model.scenario.load_scenario`."""
