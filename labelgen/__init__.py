"""labelgen: nuScenes-format data -> radar occupancy-grid dataset (no torch here)."""
__version__ = "0.1.0"
