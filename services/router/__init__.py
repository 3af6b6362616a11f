"""EgoSteer router service."""
