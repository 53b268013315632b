"""Index once, ship descriptors: what a build worker needs about one scene, without the dataset's tables.

The nuScenes devkit loads every table of a version in each process that opens it (about 1.3 GB of
JSON for trainval, several GB in memory). A parallel build therefore reads the tables once, in the
main process (or one Dask task), and turns each scene into a :class:`SceneDescriptor`: the LiDAR
frame list (files, timestamps, tokens, keyframe flags, ego poses, sensor calibrations), the camera
records and the map file. It is plain data (NumPy arrays, strings, dataclasses; a few hundred KB
for a 400-sweep scene with cameras) and pickles to any worker, local or Dask, which builds from it
through :class:`DescriptorSource` without ever loading the tables.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .base import CameraRecord, SceneInfo, SourceSpec

__all__ = ["SceneDescriptor", "DescriptorSource"]


@dataclass
class SceneDescriptor:
    """One scene, described (see the module docstring). Arrays are per LiDAR frame, in time order."""

    spec: SourceSpec
    info: SceneInfo
    lidar_files: list[str]                 #: absolute paths of the ``.pcd.bin`` files
    timestamps: np.ndarray                 #: (n,) int64 microseconds
    tokens: list[str]
    keyframes: np.ndarray                  #: (n,) bool
    world_from_ego: np.ndarray             #: (n, 4, 4) float64
    ego_from_sensor: np.ndarray            #: (n, 4, 4) float64, the LiDAR's calibration
    cameras: dict[str, list[CameraRecord]] = field(default_factory=dict)
    map_file: str | None = None            #: the location's map expansion file, when present

    @property
    def name(self) -> str:
        return self.info.name

    @property
    def work(self) -> int:
        """A cost estimate for scheduling: LiDAR frames plus camera images (each about as dear)."""
        return len(self.timestamps) + sum(len(v) for v in self.cameras.values())


class DescriptorSource:
    """The source protocol over described scenes (no tables): what :func:`ogmkit.build.build_scene`
    reads when it is given a :class:`SceneDescriptor`."""

    def __init__(self, *descriptors: SceneDescriptor):
        self.by_name = {d.name: d for d in descriptors}
        self.spec = descriptors[0].spec
        self._rasters: dict = {}

    def scenes(self) -> list[str]:
        return list(self.by_name)

    def scene_info(self, scene: str) -> SceneInfo:
        return self.by_name[scene].info

    def frames(self, scene: str):
        from .nuscenes import lidar_frame

        d = self.by_name[scene]
        for i, path in enumerate(d.lidar_files):
            yield lidar_frame(i, path, scene, int(d.timestamps[i]), d.tokens[i], d.world_from_ego[i],
                              d.ego_from_sensor[i], bool(d.keyframes[i]))

    def camera_records(self, scene: str) -> dict[str, list[CameraRecord]]:
        return self.by_name[scene].cameras

    def map_raster(self, scene: str, world_from_ego: np.ndarray, grid, res: float = 0.1) -> np.ndarray | None:
        from .nuscenes import SceneMapRaster

        d = self.by_name[scene]
        key = (scene, res)
        if key not in self._rasters:
            root = Path(d.spec.dataroot)
            self._rasters[key] = SceneMapRaster.of_drive(root, d.info.location, d.world_from_ego[:, :2, 3], grid, res)
        return self._rasters[key].sample(world_from_ego, grid)
