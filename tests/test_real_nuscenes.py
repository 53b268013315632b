"""The real nuScenes cut in ../shared (keyframes only) opens with the devkit."""
from __future__ import annotations

import numpy as np

from conftest import REAL_NUSCENES, require


def test_real_cut_opens_and_reads_keyframes():
    from nuscenes.nuscenes import NuScenes
    from nuscenes.utils.data_classes import LidarPointCloud
    root = require(REAL_NUSCENES)
    nusc = NuScenes(version="v1.0-mini", dataroot=str(root), verbose=False)
    assert [s["name"] for s in nusc.scene] == ["scene-0523"]
    n = 0
    for sample in nusc.sample:
        path = nusc.get_sample_data_path(sample["data"]["LIDAR_TOP"])
        pc = LidarPointCloud.from_file(path)
        assert 30_000 < pc.points.shape[1] < 40_000
        assert np.isfinite(pc.points).all()
        n += 1
    assert n == 10
