"""model: the shared model of the system: scenario files, kinematics (eq. 6), the link model.

Layer 1: imports only ``protocol`` (and numpy); no Zenoh, no node, no process.
"""
