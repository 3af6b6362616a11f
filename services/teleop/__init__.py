"""EgoSteer teleop service."""
