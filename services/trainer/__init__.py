"""EgoSteer trainer service."""
