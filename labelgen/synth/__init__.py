"""Synthetic nuScenes-format dataroot: procedural street worlds seen by LIDAR_TOP and five radars.

world (streets, lots, scenery, movers) -> cast (3-D ray/box kernel) -> lidar, radar (sensor
models) -> writer (nuScenes tables and PCD files); stats compares a dataroot with the real scene.
The lidar (32 beams, 20 Hz) and the ARS408-like radars (~13 Hz) are cast against the same
geometry, so occlusion is consistent. Nothing in labelgen's pipeline or occnet imports this package.
"""
from .lidar import simulate_lidar
from .radar import RADAR_MAX_POINTS, RADAR_TRANSPARENT, simulate_radar
from .stats import compare_dataroots, compare_stats, synth_stats
from .world import K_HEDGE, K_WALL, box_row, build_world, is_stationary_scene
from .writer import write_pcd, write_synth

__all__ = ["K_HEDGE", "K_WALL", "RADAR_MAX_POINTS", "RADAR_TRANSPARENT", "box_row", "build_world", "compare_dataroots", "compare_stats",
           "is_stationary_scene", "simulate_lidar", "simulate_radar", "synth_stats", "write_pcd", "write_synth"]
