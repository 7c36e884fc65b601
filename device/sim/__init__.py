"""The simulated device: a seeded neck with exact ground truth, B-mode synthesis, physiology and contact."""
