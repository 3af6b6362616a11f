"""EgoSteer monitor service."""
