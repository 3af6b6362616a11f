"""EgoSteer services: one library core per service and a thin Zenoh wrapper around it."""
