#!/usr/bin/env python3
"""LeRobot's own loader on the samples of `sparkvla bench loader`: `LeRobotDataset` with its
default video backend and the action chunk through `delta_timestamps`, read by a torch
`DataLoader` with as many workers as the Rust run has threads. Each sample is the frame at t
(chunk of `--horizon` actions, state, every camera) and the frame at the subtask onset (every
camera), as a decision sample needs them.

Prints one JSON line: samples, seconds, a checksum comparable with the Rust run (the
quantile-normalised chunk, zero past the episode's end, plus the first byte of each camera's
image at t), the lerobot version and the video backend.
"""
import argparse
import csv
import json
import time

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

import lerobot
from lerobot.datasets.lerobot_dataset import LeRobotDataset


class DecisionSamples(Dataset):
    def __init__(self, dataset, rows, cameras):
        self.dataset, self.rows, self.cameras = dataset, rows, cameras
        self.starts = [int(e["dataset_from_index"]) for e in dataset.meta.episodes]

    def __len__(self):
        return len(self.rows)

    def __getitem__(self, i):
        episode, t, onset = self.rows[i]
        now = self.dataset[self.starts[episode] + t]
        then = self.dataset[self.starts[episode] + onset]
        return {
            "action": now["action"],
            "action_is_pad": now["action_is_pad"],
            "state": now["observation.state"],
            "images": torch.stack([now[c] for c in self.cameras]),
            "onset_images": torch.stack([then[c] for c in self.cameras]),
        }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--samples", required=True)
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--batch", type=int, default=32)
    args = ap.parse_args()
    with open(args.samples) as f:
        rows = [(int(r["episode"]), int(r["t"]), int(r["onset"])) for r in csv.DictReader(f)]
    probe = LeRobotDataset(repo_id="sparkvla/bench", root=args.dataset)
    fps = probe.meta.fps
    dataset = LeRobotDataset(
        repo_id="sparkvla/bench",
        root=args.dataset,
        delta_timestamps={"action": [i / fps for i in range(args.horizon)]},
    )
    cameras = sorted(k for k, f in dataset.meta.features.items() if f["dtype"] in ("image", "video"))
    stats = dataset.meta.stats["action"]
    q01, q99 = np.asarray(stats["q01"], dtype=np.float32), np.asarray(stats["q99"], dtype=np.float32)
    loader = DataLoader(
        DecisionSamples(dataset, rows, cameras), batch_size=args.batch, num_workers=args.workers, shuffle=False
    )
    checksum = 0.0
    start = time.perf_counter()
    for batch in loader:
        chunk = batch["action"].numpy()
        normalised = np.clip(2.0 * (chunk - q01) / (q99 - q01 + 1e-6) - 1.0, -1.0, 1.0)
        normalised[batch["action_is_pad"].numpy()] = 0.0
        checksum += float(normalised.astype(np.float64).sum())
        checksum += float((batch["images"][:, :, 0, 0, 0] * 255.0).round().sum())
    seconds = time.perf_counter() - start
    print(
        json.dumps(
            {
                "samples": len(rows),
                "seconds": seconds,
                "checksum": checksum,
                "lerobot": lerobot.__version__,
                "backend": dataset.video_backend,
            }
        )
    )


if __name__ == "__main__":
    main()
