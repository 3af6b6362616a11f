"""EgoSteer controller service."""
