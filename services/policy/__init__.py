"""EgoSteer policy service."""
