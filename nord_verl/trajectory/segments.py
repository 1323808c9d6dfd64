"""Cut 10 Hz pose logs into 0.5 s k-disc segments (anchors.md §2, step 1).

A segment is 6 poses (t = 0, 0.1, ..., 0.5 s) expressed in the frame of its first pose, so
its pose 0 is (0, 0, 0). Windows start every 5 steps (a 0.5 s stride), as in CAT-K / SMART.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from nord_verl.trajectory.se2 import relative, wrap_angle

SEGMENT_STEPS = 5  # 10 Hz steps per token (0.5 s)
SEGMENT_POSES = SEGMENT_STEPS + 1  # poses per segment, first one included
SEGMENT_HZ = 10.0  # [Hz]
MAX_HEADING_STEP = 1.5  # [rad] per 0.1 s; larger jumps are heading flips (CAT-K), window dropped


@dataclass
class SegmentStats:
    """What happened to the input windows; reported in the codebook's build description."""

    trajectories: int = 0
    windows: int = 0
    dropped_non_finite: int = 0
    dropped_heading_flip: int = 0

    @property
    def kept(self) -> int:
        return self.windows - self.dropped_non_finite - self.dropped_heading_flip


def _as_trajectory_arrays(trajectories_10hz: np.ndarray | Iterable[np.ndarray]) -> Iterator[np.ndarray]:
    """Yield [n, T, 3] blocks from an [N, T, 3] array, one [T, 3] array, or an iterable of either."""
    if isinstance(trajectories_10hz, np.ndarray):
        blocks: Iterable[np.ndarray] = [trajectories_10hz]
    else:
        blocks = trajectories_10hz
    for index, block in enumerate(blocks):
        block = np.asarray(block)
        if block.ndim == 2:
            block = block[None]
        if block.ndim != 3 or block.shape[-1] != 3:
            raise ValueError(
                f"trajectories_10hz[{index}] must have shape [N, T, 3] or [T, 3] (x, y, heading), got {block.shape}"
            )
        yield block


def cut_segments(
    trajectories_10hz: np.ndarray | Iterable[np.ndarray], chunk_size: int = 65536
) -> tuple[np.ndarray, SegmentStats]:
    """All valid 0.5 s segments of the 10 Hz logs -> (segments [M, 6, 3] float32, stats).

    Logs shorter than 6 poses contribute nothing. Windows with a non-finite pose or a heading
    jump above ``MAX_HEADING_STEP`` between consecutive poses are dropped and counted.
    """
    stats = SegmentStats()
    parts: list[np.ndarray] = []
    window = np.arange(SEGMENT_POSES)
    for block in _as_trajectory_arrays(trajectories_10hz):
        stats.trajectories += block.shape[0]
        starts = np.arange(0, block.shape[1] - SEGMENT_STEPS, SEGMENT_STEPS)
        if starts.size == 0:
            continue
        index = starts[:, None] + window  # [S, 6]
        for lo in range(0, block.shape[0], chunk_size):
            poses = np.asarray(block[lo : lo + chunk_size], dtype=np.float64)[:, index]  # [n, S, 6, 3]
            poses = poses.reshape(-1, SEGMENT_POSES, 3)
            stats.windows += poses.shape[0]
            finite = np.isfinite(poses).all(axis=(1, 2))
            heading_step = np.abs(wrap_angle(np.diff(poses[..., 2], axis=1)))
            flip = finite & (np.where(np.isfinite(heading_step), heading_step, 0.0) > MAX_HEADING_STEP).any(axis=1)
            stats.dropped_non_finite += int((~finite).sum())
            stats.dropped_heading_flip += int(flip.sum())
            poses = poses[finite & ~flip]
            parts.append(relative(poses[:, :1], poses).astype(np.float32))
    segments = np.concatenate(parts) if parts else np.zeros((0, SEGMENT_POSES, 3), np.float32)
    return segments, stats
