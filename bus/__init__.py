"""bus: the Zenoh edge every node shares: key names, session config, access control, node flags.

Layer 2: imports ``model`` and ``protocol``; no vehicle, controller or recorder logic.
"""
