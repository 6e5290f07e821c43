"""Training data from the engine itself: windows and rasters come from `visionnet_py`, so the
reference trains on exactly what the Rust engine infers from.

A split is a list of tracks files (`splits.fold_files`).
"""

from __future__ import annotations

import math
import random
from pathlib import Path

import numpy as np
import torch
import visionnet_py as vp


def load_windows(files: list[Path], t_obs: int, t_pred: int, stride: int, width: float) -> list[dict]:
    out = []
    for f in files:
        tracks = vp.read_tracks(str(f))
        out.extend(vp.windows(tracks, t_obs=t_obs, t_pred=t_pred, stride=stride, default_width=width))
    return out


def _select_targets(r: dict, keep: np.ndarray) -> dict:
    """Keeps targets `keep` (sorted indices) of a rasterised window and their pairs."""
    pair_target = r["pair_target"]
    pair_keep = np.isin(pair_target, keep)
    remap = -np.ones(len(r["ogm"]), dtype=np.int64)
    remap[keep] = np.arange(len(keep))
    old_rows = np.flatnonzero(pair_keep)
    row_remap = -np.ones(len(pair_target), dtype=np.int64)
    row_remap[old_rows] = np.arange(len(old_rows))
    return {
        "ogm": r["ogm"][keep],
        "features": r["features"][pair_keep],
        "basic_dis": r["basic_dis"][pair_keep],
        "noise_dis": r["noise_dis"][pair_keep],
        "pair_target": remap[pair_target[pair_keep]],
        "self_pair": row_remap[r["self_pair"][keep]],
        "ogm_gt": r["ogm_gt"][keep],
        "valid": r["valid"][keep],
        # The future OGMs in the target frame for L_d, where the predicted maps are elsewhere.
        **({"ogm_gt_d": r["ogm_gt_d"][keep]} if "ogm_gt_d" in r else {}),
    }


def _concat(parts: list[dict]) -> dict[str, torch.Tensor]:
    n_off, p_off = 0, 0
    pair_target, self_pair = [], []
    for part in parts:
        pair_target.append(part["pair_target"] + n_off)
        self_pair.append(part["self_pair"] + p_off)
        n_off += len(part["ogm"])
        p_off += len(part["features"])
    keys = ["ogm", "features", "basic_dis", "noise_dis", "ogm_gt", "valid"]
    if "ogm_gt_d" in parts[0]:
        keys.append("ogm_gt_d")
    batch = {k: torch.from_numpy(np.concatenate([p[k] for p in parts])) for k in keys}
    batch["pair_target"] = torch.from_numpy(np.concatenate(pair_target))
    batch["self_pair"] = torch.from_numpy(np.concatenate(self_pair))
    return batch


class Batches:
    """Batches of `batch` targets drawn from shuffled windows; each epoch has its own order,
    fixed by (seed, epoch), so training can resume at any batch."""

    def __init__(self, windows: list[dict], config: dict, batch: int, seed: int, flip: bool = False,
                 reverse: bool = False, scale: float = 1.0, shard: tuple[int, int] = (0, 1),
                 turn_standing: float = 0.0):
        self.windows, self.config, self.batch, self.seed = windows, config, batch, seed
        self.flip, self.reverse, self.scale = flip, reverse, scale
        self.turn_standing = turn_standing
        self.t_obs = config["t_obs"]
        # (rank, workers) of data-parallel training: every worker draws the same global batches
        # and rasterises its own contiguous share of each one's targets.
        self.rank, self.workers = shard

    def share(self, items: list[tuple[int, list[int]]]) -> list[tuple[int, list[int]]]:
        """This worker's share of a global batch's (window, targets) items: a contiguous run of
        about 1 / workers of its targets (all of them where the batch has fewer targets than
        there are workers, so that no worker has an empty batch)."""
        if self.workers == 1:
            return items
        pairs = [(w, t) for w, keep in items for t in keep]
        if len(pairs) < self.workers:
            return items
        lo = len(pairs) * self.rank // self.workers
        hi = len(pairs) * (self.rank + 1) // self.workers
        out: list[tuple[int, list[int]]] = []
        for w, t in pairs[lo:hi]:
            if out and out[-1][0] == w:
                out[-1][1].append(t)
            else:
                out.append((w, [t]))
        return out

    def epoch(self, epoch: int, start: int = 0):
        rng = random.Random(self.seed * 1_000_003 + epoch)
        order = list(range(len(self.windows)))
        rng.shuffle(order)
        plan: list[list[tuple[int, list[int]]]] = []
        current, have = [], 0
        for w in order:
            a = len(self.windows[w]["agent_ids"])
            targets = list(range(a))
            rng.shuffle(targets)
            while targets:
                take = targets[: self.batch - have]
                targets = targets[len(take):]
                current.append((w, sorted(take)))
                have += len(take)
                if have == self.batch:
                    plan.append(current)
                    current, have = [], 0
        if current:
            plan.append(current)
        flips = [rng.random() < 0.5 for _ in range(len(plan))]
        # Drawn after the flips so that a run without --reverse keeps its data order and flips.
        reverses = [rng.random() < 0.5 for _ in range(len(plan))]
        # Drawn last, for the same reason: log-uniform in [1 / scale, scale] (exactly 1 at scale 1).
        log_s = math.log(self.scale)
        scales = [math.exp(rng.uniform(-log_s, log_s)) for _ in range(len(plan))]
        for k in range(start, len(plan)):
            # The standing targets' random headings (--turn-standing), from their own stream.
            turns = np.random.default_rng([self.seed, epoch, k]) if self.turn_standing > 0 else None
            yield k, len(plan), self._make(self.share(plan[k]), flips[k] and self.flip, reverses[k] and self.reverse,
                                           scales[k], turns)

    def _make(self, items, flip: bool, reverse: bool = False, scale: float = 1.0,
              turns: np.random.Generator | None = None) -> dict[str, torch.Tensor]:
        """Rasterises one batch. `flip` mirrors the scene (y -> -y); `reverse` plays each window
        backwards in time (every agent is present in all of a window's frames, so the reversed
        window is a window too: its last frames become the observed ones); `scale` multiplies
        every position (so every speed and spacing) by that factor, widths unchanged."""
        parts = []
        for w, keep in items:
            win = self.windows[w]
            pos = win["positions"]
            if flip:
                pos = pos * np.array([1.0, -1.0])
            if reverse:
                pos = pos[:, ::-1]
            if scale != 1.0:
                pos = pos * scale
            if turns is not None:
                pos = self._turn_standing(pos, turns)
            r = vp.rasterize(np.ascontiguousarray(pos[:, : self.t_obs]),
                             future=np.ascontiguousarray(pos[:, self.t_obs:]),
                             widths=win["widths"], config=self.config)
            parts.append(_select_targets(r, np.asarray(keep, dtype=np.int64)))
        return _concat(parts)

    def _turn_standing(self, pos: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Gives every agent whose last observed step is shorter than `turn_standing * dt`
        metres (someone standing still) a random heading: its last observed position becomes
        the one before it plus 1.5 mm in a random direction (past the engine's 1 mm below which
        a step carries no heading), so its target frame turns at random and nothing else
        moves by more than that step."""
        t = self.t_obs
        step = pos[:, t - 1] - pos[:, t - 2]
        still = np.linalg.norm(step, axis=-1) < self.turn_standing * self.config["dt"]
        phi = rng.uniform(0.0, 2.0 * np.pi, size=len(pos))
        if not still.any():
            return pos
        pos = np.array(pos, dtype=np.float64, copy=True)
        nudge = 1.5e-3 * np.stack([np.cos(phi), np.sin(phi)], axis=-1)
        pos[still, t - 1] = pos[still, t - 2] + nudge[still]
        return pos

