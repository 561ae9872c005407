"""Torch datasets and data loaders over WarehouseSTL MCAP episodes."""
