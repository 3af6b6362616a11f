"""Evaluation in simulation: randomized seeded trials, success tables, steerability, RTC ablation."""
