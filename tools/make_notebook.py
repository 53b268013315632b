"""Build notebooks/quickstart.ipynb from the cells below (edit here, then run this script)."""
from pathlib import Path

import nbformat as nbf

CELLS = [
    ("md", """# ogmkit quickstart

This notebook walks through what the project can do on its synthetic world. It is executed by the
test suite (`tests/test_notebook.py`), so every cell here runs."""),
    ("md", """## 1. A synthetic driving world, written as a nuScenes dataroot

`generate` (or `ogmkit synth nuscenes --out DIR`) simulates a city, its traffic and a nuScenes-like
sensor rig, and writes the real nuScenes file formats."""),
    ("code", """import tempfile, json
from pathlib import Path
from ogmkit.synth.write_nuscenes import SynthConfig, generate

root = Path(tempfile.mkdtemp()) / "nuscenes"
manifest = generate(root, SynthConfig(n_scenes=1, seconds=2.0, seed=1, locations=("singapore-onenorth",)))
print(json.dumps(manifest["scenes"], indent=1))"""),
    ("md", """## 2. Open it with the official devkit"""),
    ("code", """from nuscenes.nuscenes import NuScenes
nusc = NuScenes(version="v1.0-synth", dataroot=str(root), verbose=False)
scene = nusc.scene[0]
print(scene["name"], "-", scene["description"])
sample = nusc.get("sample", scene["first_sample_token"])
print("channels:", sorted(sample["data"]))"""),
    ("md", """## 3. A LiDAR sweep and its lidarseg labels"""),
    ("code", """import numpy as np
from nuscenes.utils.data_classes import LidarPointCloud
sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
pc = LidarPointCloud.from_file(str(root / sd["filename"]))
rec = [r for r in nusc.lidarseg if r["sample_data_token"] == sd["token"]][0]
labels = np.fromfile(root / rec["filename"], dtype=np.uint8)
names = {c["index"]: c["name"] for c in nusc.category}
counts = np.bincount(labels, minlength=32)
print(pc.points.shape[1], "points")
for idx in np.nonzero(counts)[0]:
    print(f"  {names[idx]:28s} {counts[idx]:6d}")"""),
    ("md", """## 4. The map expansion"""),
    ("code", """from nuscenes.map_expansion.map_api import NuScenesMap
m = NuScenesMap(dataroot=str(root), map_name="singapore-onenorth")
ep = nusc.get("ego_pose", sd["ego_pose_token"])
mask = m.get_map_mask((ep["translation"][0], ep["translation"][1], 60, 60), 0,
                      ["drivable_area", "ped_crossing", "walkway"], (180, 180))
print({name: round(float(layer.mean()), 3) for name, layer in zip(["drivable_area", "ped_crossing", "walkway"], mask)})"""),
    ("md", """## 5. A picture of the keyframe"""),
    ("code", """from IPython.display import Image
from ogmkit.synth.preview import render_keyframe
png = render_keyframe(root, "v1.0-synth", root.parent / "keyframe.png", sample_index=2)
Image(filename=str(png), width=900)"""),
]


def main():
    nb = nbf.v4.new_notebook()
    nb.cells = [nbf.v4.new_markdown_cell(src) if kind == "md" else nbf.v4.new_code_cell(src) for kind, src in CELLS]
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    out = Path(__file__).resolve().parents[1] / "notebooks" / "quickstart.ipynb"
    nbf.write(nb, out)
    print(out)


if __name__ == "__main__":
    main()
