"""EgoSteer curation service."""
