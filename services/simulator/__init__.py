"""EgoSteer simulator service."""
