"""controller: the OCP (eqs. 8-9), trigger policies, the sans-IO Controller and its Zenoh node.

Layer 3 (beside ``vehicle_sim``, neither imports the other): imports ``bus``, ``model``, ``protocol``.
"""
