"""Writes the LeRobot interop fixtures with the `lerobot` package itself.

    python scripts/make_lerobot_fixtures.py crates/data/tests/fixtures/lerobot

Needs `lerobot==0.4.4` (`bash scripts/setup-lerobot.sh` puts it in `.venv-lerobot`). Each
fixture is a v3.0 dataset of two episodes of 15 frames at 10 fps with one camera,
`observation.images.front` (64 × 48, a gradient with a square that moves 3 px a frame, so
a frame decoded from the wrong timestamp is far from the right one):

- `images`: the camera stored as PNG images in the parquet;
- `av1`, `h264`, `hevc`: the camera stored as video (`yuv420p`, one mp4 for both episodes),
  encoded by LeRobot's own writer with that codec;
- `h264-yuv444p`: `h264` re-encoded by LeRobot's `encode_video_frames` with
  `pix_fmt="yuv444p"`;
- `h264-v2.1`: the same data in LeRobot's v2.1 layout (which 0.4.4 no longer writes: its
  files are laid out here by hand), one mp4 per episode encoded by `encode_video_frames`,
  and per-episode statistics in `episodes_stats.jsonl` from LeRobot's `compute_episode_stats`
  instead of a `stats.json`, as v2.1 keeps them.

Beside each video fixture, `expected/frame-EEE-TTT.png` holds what LeRobot's `pyav` video
backend returns for frame T of episode E (the RGB uint8 it decodes, before its float
conversion), for the frames the tests check.
"""

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from PIL import Image

from lerobot.datasets.compute_stats import compute_episode_stats
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.datasets.video_utils import decode_video_frames, encode_video_frames

CAMERA = "observation.images.front"
FPS = 10
FRAMES = 15
EPISODES = 2
WIDTH, HEIGHT = 64, 48
CHECKED = [(0, 0), (0, 7), (0, 14), (1, 0), (1, 9), (1, 14)]


def picture(episode: int, t: int) -> np.ndarray:
    y, x = np.mgrid[0:HEIGHT, 0:WIDTH]
    image = np.stack([x * 4, y * 5, np.full_like(x, 60 + 90 * episode)], axis=-1).astype(np.uint8)
    left, top = 4 + 3 * t, 10 + 6 * episode
    image[top : top + 12, left : left + 12] = [250, 250, 40]
    return image


def features(storage: str) -> dict:
    return {
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["dx", "dy"]},
        CAMERA: {"dtype": storage, "shape": (HEIGHT, WIDTH, 3), "names": ["height", "width", "channels"]},
    }


def write(root: Path, storage: str, vcodec: str = "libsvtav1") -> None:
    dataset = LeRobotDataset.create(
        repo_id=f"sparkvla/fixture-{root.name}",
        fps=FPS,
        features=features(storage),
        root=root,
        use_videos=storage == "video",
        vcodec=vcodec,
    )
    for episode in range(EPISODES):
        for t in range(FRAMES):
            dataset.add_frame(
                {
                    "observation.state": np.array([t, episode], dtype=np.float32),
                    "action": np.array([1.0, -0.5 * episode], dtype=np.float32),
                    CAMERA: picture(episode, t),
                    "task": f"move the square, take {episode}",
                }
            )
        dataset.save_episode()
    dataset.finalize()


def reencode_yuv444p(root: Path) -> None:
    """Re-encodes the camera's one mp4 as H.264 yuv444p from the frames LeRobot decodes."""
    info_path = root / "meta/info.json"
    info = json.loads(info_path.read_text())
    video = root / "videos" / CAMERA / "chunk-000/file-000.mp4"
    frames_dir = root / "tmp-frames"
    frames_dir.mkdir()
    index = 0
    for episode in range(EPISODES):
        for t in range(FRAMES):
            Image.fromarray(picture(episode, t)).save(frames_dir / f"frame-{index:06d}.png")
            index += 1
    encode_video_frames(frames_dir, video, FPS, vcodec="h264", pix_fmt="yuv444p", overwrite=True)
    shutil.rmtree(frames_dir)
    info["features"][CAMERA]["info"]["video.pix_fmt"] = "yuv444p"
    info_path.write_text(json.dumps(info, indent=4))


def write_expected(root: Path) -> None:
    dataset = LeRobotDataset(repo_id=f"sparkvla/fixture-{root.name}", root=root, video_backend="pyav")
    out = root / "expected"
    out.mkdir()
    for episode, t in CHECKED:
        start = int(dataset.meta.episodes[episode]["dataset_from_index"])
        item = dataset[start + t]
        assert int(item["frame_index"]) == t and int(item["episode_index"]) == episode
        # LeRobot returns float32 in [0, 1] made from the decoder's uint8: undo that exactly.
        rgb = (item[CAMERA].permute(1, 2, 0).numpy() * 255.0).round().astype(np.uint8)
        Image.fromarray(rgb).save(out / f"frame-{episode:03d}-{t:03d}.png")
    # The same frames straight from the decoder, as a check of the undoing above.
    video = root / "videos" / CAMERA / "chunk-000/file-000.mp4"
    from_ts = float(dataset.meta.episodes[1][f"videos/{CAMERA}/from_timestamp"])
    direct = decode_video_frames(video, [from_ts + 9 / FPS], dataset.tolerance_s, backend="pyav")
    expected = np.asarray(Image.open(out / "frame-001-009.png"))
    assert np.array_equal((direct[0].permute(1, 2, 0).numpy() * 255.0).round().astype(np.uint8), expected)


def write_v21(source: Path, root: Path) -> None:
    """Lays the v3.0 fixture `source` out as LeRobot v2.1: per-episode parquet and mp4 files,
    `episodes.jsonl`, `tasks.jsonl`."""
    info = json.loads((source / "meta/info.json").read_text())
    data = pq.read_table(source / "data/chunk-000/file-000.parquet")
    tasks = pq.read_table(source / "meta/tasks.parquet").to_pandas()
    (root / "meta").mkdir(parents=True)
    info["codebase_version"] = "v2.1"
    info["data_path"] = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    info["video_path"] = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
    info["total_chunks"] = 1
    info["total_videos"] = EPISODES
    for key in ("data_files_size_in_mb", "video_files_size_in_mb"):
        info.pop(key, None)
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    (root / "meta/tasks.jsonl").write_text(
        "".join(json.dumps({"task_index": int(i), "task": t}) + "\n" for t, i in zip(tasks.index, tasks["task_index"]))
    )
    episodes = []
    episode_stats = []
    numeric = {k: info["features"][k] for k in ("observation.state", "action")}
    for episode in range(EPISODES):
        rows = data.filter(pc.equal(data["episode_index"], episode))
        out = root / f"data/chunk-000/episode_{episode:06d}.parquet"
        out.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(rows, out)
        task = tasks.index[int(rows["task_index"][0].as_py())]
        episodes.append({"episode_index": episode, "tasks": [task], "length": rows.num_rows})
        values = {k: np.asarray(rows[k].to_pylist(), dtype=np.float32) for k in numeric}
        stats = compute_episode_stats(values, numeric)
        episode_stats.append(
            {"episode_index": episode, "stats": {k: {s: np.asarray(v).tolist() for s, v in st.items()} for k, st in stats.items()}}
        )
        frames_dir = root / "tmp-frames"
        frames_dir.mkdir()
        for t in range(FRAMES):
            Image.fromarray(picture(episode, t)).save(frames_dir / f"frame-{t:06d}.png")
        video = root / f"videos/chunk-000/{CAMERA}/episode_{episode:06d}.mp4"
        encode_video_frames(frames_dir, video, FPS, vcodec="h264", overwrite=True)
        shutil.rmtree(frames_dir)
    (root / "meta/episodes.jsonl").write_text("".join(json.dumps(e) + "\n" for e in episodes))
    (root / "meta/episodes_stats.jsonl").write_text("".join(json.dumps(e) + "\n" for e in episode_stats))
    out = root / "expected"
    out.mkdir()
    for episode, t in CHECKED:
        video = root / f"videos/chunk-000/{CAMERA}/episode_{episode:06d}.mp4"
        frame = decode_video_frames(video, [t / FPS], 1e-4, backend="pyav")[0]
        rgb = (frame.permute(1, 2, 0).numpy() * 255.0).round().astype(np.uint8)
        Image.fromarray(rgb).save(out / f"frame-{episode:03d}-{t:03d}.png")


def main() -> None:
    out = Path(sys.argv[1])
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    write(out / "images", "image")
    for name, vcodec in [("av1", "libsvtav1"), ("h264", "h264"), ("hevc", "hevc")]:
        write(out / name, "video", vcodec)
        write_expected(out / name)
    write(out / "h264-yuv444p", "video", "h264")
    reencode_yuv444p(out / "h264-yuv444p")
    write_expected(out / "h264-yuv444p")
    write_v21(out / "h264", out / "h264-v2.1")


if __name__ == "__main__":
    main()
