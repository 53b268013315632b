"""Write ogmkit/manifests/*.json: the official nuScenes splits (from the devkit) and the synthetic splits."""
import json
from pathlib import Path

from nuscenes.utils.splits import create_splits_scenes

OUT = Path(__file__).resolve().parents[1] / "ogmkit" / "manifests"


def main():
    OUT.mkdir(exist_ok=True)
    splits = create_splits_scenes(verbose=False)
    (OUT / "nuscenes_splits.json").write_text(json.dumps(
        {"source": "nuscenes-devkit 1.2.0 nuscenes.utils.splits.create_splits_scenes()",
         "splits": {k: sorted(v) for k, v in splits.items()}}, indent=1))
    # Synthetic scenes synth-NNNN: every fifth scene (index % 5 == 4) is validation.
    names = [f"synth-{i:04d}" for i in range(1000)]
    (OUT / "synthetic_splits.json").write_text(json.dumps(
        {"source": "ogmkit synth: scene index % 5 == 4 is val, the rest train (first 1000 indices)",
         "splits": {"train": [n for i, n in enumerate(names) if i % 5 != 4],
                    "val": [n for i, n in enumerate(names) if i % 5 == 4]}}, indent=0))
    print(sorted(splits))


if __name__ == "__main__":
    main()
