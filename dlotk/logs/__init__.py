"""MCAP episode logs, datasets, and the Arrow cache that training loads from."""
