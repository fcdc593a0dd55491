"""Opens datasets written by sparkvla in the `lerobot` package and checks that LeRobot reads
what sparkvla wrote: every frame's task text, state and action, and every camera frame.

    .venv-lerobot/bin/python scripts/check_lerobot_interop.py SPARKVLA_BINARY WORKDIR

Writes into WORKDIR (which must not exist) a synthetic dataset (`sparkvla dataset synth`) and
collected ones (`sparkvla collect`, the MuJoCo suite: PNG cameras, and cameras stored as AV1
and H.264 video with `--video`), then for frames spread over each:
- `LeRobotDataset[i]["task"]` is the instruction of the frame's episode as sparkvla's
  `meta/episodes` lists it;
- `observation.state` and `action` equal the values in the data parquet;
- each camera's image (LeRobot's float in [0, 1] times 255) equals the PNG `sparkvla dataset
  frame` writes for that frame (video: both decode the same mp4, within 1 of 255).
Prints one line per dataset and exits non-zero on the first mismatch.
"""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from PIL import Image

from lerobot.datasets.lerobot_dataset import LeRobotDataset


def run(*args: str) -> None:
    subprocess.run(args, check=True, stdout=subprocess.DEVNULL)


def check(binary: str, root: Path) -> str:
    dataset = LeRobotDataset(repo_id=f"sparkvla/{root.name}", root=root, video_backend="pyav")
    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    data = pq.read_table(sorted((root / "data").rglob("*.parquet"))[0]).to_pylist()
    cameras = [k for k, f in dataset.meta.features.items() if f["dtype"] in ("image", "video")]
    indices = sorted(set(np.linspace(0, len(dataset) - 1, 12).round().astype(int).tolist()))
    for i in indices:
        item = dataset[i]
        episode = int(item["episode_index"])
        frame = int(item["frame_index"])
        row = data[i]
        assert (row["episode_index"], row["frame_index"]) == (episode, frame), f"row {i}"
        instruction = episodes[episode]["tasks"][0]
        assert item["task"] == instruction, f"frame {i}: LeRobot reads task {item['task']!r}, sparkvla wrote {instruction!r}"
        for key in ("observation.state", "action"):
            assert np.array_equal(item[key].numpy(), np.asarray(row[key], dtype=np.float32)), f"frame {i}: {key}"
        for camera in cameras:
            png = root.parent / f"{root.name}-{camera}-{i}.png"
            run(binary, "dataset", "frame", "--dataset", str(root), "--episode", str(episode),
                "--frame", str(frame), "--camera", camera, "--out", str(png))
            ours = np.asarray(Image.open(png).convert("RGB"))
            theirs = (item[camera].permute(1, 2, 0).numpy() * 255.0).round().astype(np.uint8)
            worst = int(np.abs(ours.astype(np.int16) - theirs.astype(np.int16)).max())
            allowed = 1 if dataset.meta.features[camera]["dtype"] == "video" else 0
            assert worst <= allowed, f"frame {i}: camera {camera} differs by up to {worst}"
    return f"{root.name}: {len(dataset)} frames, {dataset.meta.total_episodes} episodes, cameras {', '.join(cameras)}: {len(indices)} frames checked, all equal"


def main() -> None:
    binary, work = sys.argv[1], Path(sys.argv[2])
    work.mkdir(parents=True)
    synthetic = work / "synthetic"
    run(binary, "dataset", "synth", "--out", str(synthetic), "--episodes", "3", "--image-size", "32")
    roots = [synthetic]
    for name, video in [("collected", []), ("collected-av1", ["--video", "av1"]), ("collected-h264", ["--video", "h264"])]:
        root = work / name
        run(binary, "collect", "--split", "train", "--kind", "demo", "--episodes", "2", "--out", str(root), *video)
        roots.append(root)
    for root in roots:
        print(check(binary, root))


if __name__ == "__main__":
    main()
