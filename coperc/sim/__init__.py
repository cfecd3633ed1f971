"""The simulated world: traffic, cameras, BEV ground truth."""
