"""A picture of one synthetic (or real) nuScenes keyframe: LiDAR bird's-eye view and the six cameras."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .._optional import optional_import

# Colours per lidarseg class index (subset used by the synthetic world; others grey).
CLASS_COLORS = {
    2: (0.90, 0.10, 0.10), 9: (0.9, 0.6, 0.1), 16: (0.55, 0.2, 0.8), 17: (0.10, 0.45, 0.95),
    23: (0.95, 0.55, 0.0), 24: (0.45, 0.45, 0.45), 26: (0.75, 0.65, 0.75), 27: (0.55, 0.75, 0.35),
    28: (0.55, 0.35, 0.25), 30: (0.10, 0.60, 0.10),
}
CAMERA_ORDER = ["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"]


def render_keyframe(dataroot: str | Path, version: str, out: str | Path, sample_index: int = 0,
                    scene_index: int = 0, extent_m: float = 40.0) -> Path:
    """Write a PNG of one keyframe: labelled points (ego frame, x forward up) with the annotation boxes,
    beside the six camera images. Returns the path written."""
    matplotlib = optional_import("matplotlib")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image
    NuScenes = optional_import("nuscenes.nuscenes").NuScenes
    from nuscenes.utils.data_classes import LidarPointCloud
    from pyquaternion import Quaternion

    nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    scene = nusc.scene[scene_index]
    tok = scene["first_sample_token"]
    for _ in range(sample_index):
        tok = nusc.get("sample", tok)["next"] or tok
    sample = nusc.get("sample", tok)
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    pc = LidarPointCloud.from_file(str(Path(dataroot) / sd["filename"]))
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    pc.rotate(Quaternion(cs["rotation"]).rotation_matrix)
    pc.translate(np.array(cs["translation"]))
    labels = None
    if hasattr(nusc, "lidarseg"):
        rec = [r for r in nusc.lidarseg if r["sample_data_token"] == sd["token"]]
        if rec:
            labels = np.fromfile(Path(dataroot) / rec[0]["filename"], dtype=np.uint8)
    x, y = pc.points[0], pc.points[1]
    if labels is not None:
        col = np.array([CLASS_COLORS.get(int(c), (0.6, 0.6, 0.6)) for c in range(32)])[labels]
    else:
        col = plt.cm.viridis(np.clip((pc.points[2] + 2) / 4, 0, 1))
    fig = plt.figure(figsize=(16, 6.2), dpi=100)
    ax = fig.add_axes([0.01, 0.03, 0.36, 0.92])
    # Image convention of the grids: x forward is up, y left is left.
    ax.scatter(-y, x, s=1.2, c=col, linewidths=0)
    _, boxes, _ = nusc.get_sample_data(sd["token"])
    for b in boxes:                       # boxes come in the sensor frame: move them to the ego frame
        b.rotate(Quaternion(cs["rotation"]))
        b.translate(np.array(cs["translation"]))
        c = b.bottom_corners()[:2, [0, 1, 2, 3, 0]]
        ax.plot(-c[1], c[0], lw=0.8, color="k")
    ax.add_patch(plt.Rectangle((-0.87, -1.0), 1.73, 4.08, color="orange"))
    ax.set_xlim(-extent_m, extent_m)
    ax.set_ylim(-extent_m, extent_m)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    loc = nusc.get("log", scene["log_token"])["location"]
    ax.set_title(f"{scene['name']} ({loc}) t={sample_index * 0.5:.1f}s: LiDAR by lidarseg class, boxes")
    axc = fig.add_axes([0.38, 0.03, 0.61, 0.92])
    tiles = []
    for ch in CAMERA_ORDER:
        if ch in sample["data"]:
            img = Image.open(nusc.get_sample_data_path(sample["data"][ch])).convert("RGB").resize((400, 225))
            tiles.append(np.asarray(img))
        else:
            tiles.append(np.full((225, 400, 3), 255, np.uint8))
    axc.imshow(np.vstack([np.hstack(tiles[:3]), np.hstack(tiles[3:])]))
    axc.set_axis_off()
    axc.set_title("  |  ".join(CAMERA_ORDER[:3]) + "\n" + "  |  ".join(CAMERA_ORDER[3:]), fontsize=9)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out
