"""Demonstrations as training windows: Diffusion Policy's zarr replay buffer (DESIGN.md §1), or a LeRobotDataset
(`training.lerobot_dataset`), read into the same arrays.

`data/<key>` holds every step of every episode on axis 0 and `meta/episode_ends` the exclusive end of each
episode. A sample is `n_obs_steps` observations and `horizon` actions starting at the same step, padded by
repeating the first/last step at episode edges (pad_before = n_obs_steps - 1, pad_after = n_action_steps - 1),
exactly as Diffusion Policy's SequenceSampler does.
"""

from __future__ import annotations

import numpy as np
import torch
import zarr
from numpy.typing import ArrayLike

from client.protocol import is_frame_stack
from training.lerobot_dataset import collection_record, is_lerobot_dataset, read_lerobot
from training.model import limits_stats, relative_to


def read_demonstrations(
    path: str, keys: list[str] | None = None, rename: dict[str, str] | None = None
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """{key: every step of every episode on axis 0} (``keys`` and ``action``, or all) and the exclusive end of
    each episode, from a zarr replay buffer or a LeRobotDataset directory (whose feature names ``rename``
    maps to keys, see `training.lerobot_dataset.feature_key`)."""
    if is_lerobot_dataset(path):
        return read_lerobot(path, keys, rename)
    if rename:
        raise ValueError(f"{path}: renaming maps a LeRobotDataset's feature names; this is a zarr replay buffer")
    return read_replay_buffer(path, keys)


def read_replay_buffer(path: str, keys: list[str] | None = None) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Load `data/*` (or just `keys` and `action`) and `meta/episode_ends` into memory."""
    root = zarr.open(str(path), mode="r")
    if "data" not in root or "meta" not in root or "episode_ends" not in root["meta"]:
        raise ValueError(f"{path}: not a Diffusion Policy replay buffer (needs data/<key> and meta/episode_ends)")
    ends = np.asarray(root["meta"]["episode_ends"][:], dtype=np.int64)
    names = list(root["data"].keys()) if keys is None else sorted(set(keys) | {"action"})
    missing = [k for k in names if k not in root["data"]]
    if missing:
        raise ValueError(f"{path}: data/ has no {missing}; it has {sorted(root['data'].keys())}")
    for k in names:
        arr = root["data"][k]
        if arr.dtype.kind not in "biuf" or any(
            type(f).__name__ in ("Pickle", "JSON", "MsgPack") for f in (arr.filters or [])
        ):
            raise ValueError(
                f"{path}: data/{k} has dtype {arr.dtype} (filters {arr.filters}); only numeric "
                "arrays are read (object arrays would be decoded by pickle or similar)"
            )
    data = {k: np.asarray(root["data"][k][:]) for k in names}
    total = int(ends[-1]) if len(ends) else 0
    for k, v in data.items():
        if len(v) != total:
            raise ValueError(f"{path}: data/{k} has {len(v)} steps but meta/episode_ends says {total}")
    if len(ends) and (np.any(np.diff(ends) <= 0) or ends[0] <= 0):
        raise ValueError(f"{path}: meta/episode_ends must be strictly increasing and positive")
    return data, ends


def collection_attrs(path: str) -> dict:
    """What ``sim_robot.collect`` recorded about the demonstrations (task, control rate, obs spec, seeds tried,
    DART std); empty for a replay buffer written by other tools, or none at ``path`` (reading it says why);
    for another tool's LeRobotDataset, its fps as the control rate."""
    if is_lerobot_dataset(path):
        return collection_record(path)
    try:
        return dict(zarr.open_group(str(path), mode="r").attrs)
    except (zarr.errors.PathNotFoundError, zarr.errors.GroupNotFoundError, FileNotFoundError):
        return {}


def infer_obs_spec(data: dict[str, np.ndarray]) -> dict:
    """Observation spec of every non-action key: uint8 (T, H, W, 3) arrays are images, the rest low-dim."""
    spec = {}
    for k, v in data.items():
        if k == "action":
            continue
        image = is_frame_stack(v)
        spec[k] = {"shape": list(v.shape[1:]), "dtype": "uint8" if image else "float32", "image": bool(image)}
    return spec


def split_episodes(n_episodes: int, val_ratio: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Episode indices for training and validation; at least one of each when there are two or more."""
    order = np.random.default_rng(seed).permutation(n_episodes)
    n_val = min(max(1, round(n_episodes * val_ratio)), n_episodes - 1) if n_episodes > 1 and val_ratio > 0 else 0
    return np.sort(order[n_val:]), np.sort(order[:n_val])


class SequenceDataset(torch.utils.data.Dataset):
    def __init__(
        self,
        data: dict[str, np.ndarray],
        episode_ends: np.ndarray,
        episodes: np.ndarray,
        obs_keys: list[str],
        horizon: int,
        n_obs_steps: int,
        n_action_steps: int,
    ):
        self.data, self.obs_keys = data, obs_keys
        self.horizon, self.n_obs_steps = horizon, n_obs_steps
        starts = np.concatenate([[0], episode_ends[:-1]])
        pad_before, pad_after = n_obs_steps - 1, n_action_steps - 1
        windows = []
        for e in episodes:
            s, end = int(starts[e]), int(episode_ends[e])
            for w in range(s - pad_before, end - horizon + pad_after + 1):
                windows.append((w, s, end))
        self.windows = np.array(windows, dtype=np.int64).reshape(-1, 3)

    def __len__(self) -> int:
        return len(self.windows)

    def _steps(self, idx: np.ndarray, length: int) -> np.ndarray:
        """(len(idx), length) buffer indices of windows ``idx``, clipped to each episode (the padding)."""
        w, s, end = self.windows[idx].T
        return np.clip(w[:, None] + np.arange(length), s[:, None], end[:, None] - 1)

    def batch(self, idx: ArrayLike) -> dict:
        """Windows ``idx`` stacked: obs {key: (B, n_obs_steps, *shape)}, action (B, horizon, action_dim)."""
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        obs_idx = self._steps(idx, self.n_obs_steps)
        return {
            "obs": {k: torch.from_numpy(self.data[k][obs_idx]) for k in self.obs_keys},
            "action": torch.from_numpy(self.data["action"][self._steps(idx, self.horizon)].astype(np.float32)),
        }

    def __getitem__(self, i: int) -> dict:
        b = self.batch([i])
        return {"obs": {k: v[0] for k, v in b["obs"].items()}, "action": b["action"][0]}


def normalizer_stats(
    data: dict[str, np.ndarray],
    obs_spec: dict,
    obs_min_range: float = 0.0,
    relative_features: dict | None = None,
    relative_order: str = "index",
    relative_range: float = 0.0,
) -> dict:
    """Limits statistics for the action, every low-dim key and every derived relative feature
    (``PolicyConfig.relative_features``, ordered by ``relative_order``; with ``relative_range`` > 0 a fixed
    scale of 1 / relative_range instead), computed on the training data (a low-dim dimension narrower than
    ``obs_min_range`` is widened to it, see ``limits_stats``)."""
    relative_features = relative_features or {}
    stats = {"action": limits_stats(data["action"])}
    for k, s in obs_spec.items():
        if not s["image"]:
            stats[k] = limits_stats(data[k].reshape(len(data[k]), -1), min_range=obs_min_range)
    for name, (k, ref, m) in relative_features.items():
        dim = int(np.prod(obs_spec[k]["shape"]))
        if relative_range > 0:
            stats[name] = {"scale": [1.0 / relative_range] * dim, "offset": [0.0] * dim}
            continue
        flat = {q: torch.from_numpy(data[q].reshape(len(data[q]), 1, -1).astype(np.float64)) for q in (k, ref)}
        rel = relative_to(flat[k], flat[ref], m, relative_order)[:, 0].numpy()
        stats[name] = limits_stats(rel, min_range=obs_min_range)
    return stats


def action_relative_stats(windows: SequenceDataset, ref_key: str, action_dim: int) -> dict:
    """Per-row limits statistics (horizon * action_dim) of every training window's action chunk minus the first
    ``action_dim`` coordinates of ``ref_key``'s newest observation (``PolicyConfig.action_relative_to``)."""
    idx = np.arange(len(windows))
    newest = windows._steps(idx, windows.n_obs_steps)[:, -1]
    ref = windows.data[ref_key][newest].reshape(len(idx), -1)[:, None, :action_dim].astype(np.float64)
    rel = windows.data["action"][windows._steps(idx, windows.horizon)] - ref
    return limits_stats(rel.reshape(len(idx), -1))
