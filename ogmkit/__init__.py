"""ogmkit: LiDAR occupancy-grid-map (L-OGM) sequences from driving logs (nuScenes, Waymo v2)."""
__version__ = "0.1.0"
