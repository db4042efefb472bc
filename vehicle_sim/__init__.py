"""vehicle_sim: the vehicle: plant, disturbance, trajectory buffer, sans-IO Vehicle, its Zenoh node.

Layer 3 (beside ``controller``, neither imports the other): imports ``bus``, ``model``, ``protocol``.
"""
