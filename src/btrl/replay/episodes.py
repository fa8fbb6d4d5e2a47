"""Episode replay: every episode saved to disk as one `.npz`, the newest ones cached in RAM for sampling.

An episode is a dict of arrays over L = agent steps + 1 time steps (index 0 is the reset observation):

    obs          uint8   (L, H, W, 3)
    action       float32 (L, A)   action that led to obs[t]; zeros at t = 0
    reward       float32 (L,)     reward received on reaching obs[t]; 0 at t = 0
    is_first     bool    (L,)     True only at t = 0
    is_terminal  bool    (L,)     True only where the task ended (never before the last step)

and, where the env gives them (optional: older episode files without them load as before),

    state        float32 (L, S)   the task's state vector (dm_control's observation), for the probes
    video        str     (L,)     id of the background video shown ("none" on a clean render)
    frame        int32   (L,)     index of its frame shown (-1 on a clean render)

Files are named `<UTC timestamp>-<index:06d>-<L>.npz`, so their names sort by age and a folder can be
scanned (lengths included) without opening the files. The files are the source of truth: the RAM cache
only keeps the newest `capacity_frames` frames, and a resumed run calls `load()` to refill it (after
`set_aside()` has moved the episodes finished after its checkpoint into a subfolder).
"""

from __future__ import annotations

import re
import time
import warnings
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from btrl.utils.io import atomic_open, is_temporary

KEYS = ("obs", "action", "reward", "is_first", "is_terminal")
OPTIONAL_KEYS = ("state", "video", "frame")  # never needed for training; sample() leaves them out by default
_NAME = re.compile(r"^(?P<stamp>\d{8}T\d{6})-(?P<index>\d+)-(?P<length>\d+)\.npz$")


def validate_episode(episode: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Check keys, shapes and dtypes; return the episode with actions and rewards as float32.

    Raises ValueError naming the first problem found.
    """
    if not isinstance(episode, dict):
        raise TypeError(f"episode must be a dict of arrays, got {type(episode).__name__}")
    missing = [k for k in KEYS if k not in episode]
    extra = sorted(set(episode) - set(KEYS) - set(OPTIONAL_KEYS))
    if missing or extra:
        raise ValueError(f"episode keys must be {list(KEYS)} (optionally {list(OPTIONAL_KEYS)}); "
                         f"missing {missing}, unexpected {extra}")
    ep = {k: np.asarray(episode[k]) for k in (*KEYS, *OPTIONAL_KEYS) if k in episode}
    obs = ep["obs"]
    if obs.dtype != np.uint8:
        raise ValueError(f"obs must be uint8, got {obs.dtype}")
    if obs.ndim != 4 or obs.shape[-1] != 3 or obs.shape[0] < 1:
        raise ValueError(f"obs must have shape (L, H, W, 3), got {obs.shape}")
    length = obs.shape[0]
    if ep["action"].ndim != 2 or ep["action"].shape[0] != length or ep["action"].shape[1] < 1:
        raise ValueError(f"action must have shape ({length}, A), got {ep['action'].shape}")
    for key in ("reward", "is_first", "is_terminal"):
        if ep[key].shape != (length,):
            raise ValueError(f"{key} must have shape ({length},), got {ep[key].shape}")
    for key in ("action", "reward"):
        if not np.issubdtype(ep[key].dtype, np.floating):
            raise ValueError(f"{key} must be a float array (stored as float32), got {ep[key].dtype}")
        ep[key] = ep[key].astype(np.float32, copy=False)
    for key in ("is_first", "is_terminal"):
        if ep[key].dtype != np.bool_:
            raise ValueError(f"{key} must be bool, got {ep[key].dtype}")
    if not ep["is_first"][0] or ep["is_first"][1:].any():
        raise ValueError("is_first must be True at t=0 and False everywhere else")
    if ep["is_terminal"][:-1].any():
        raise ValueError("is_terminal may only be True at the last step of an episode")
    _validate_optional(ep, length)
    return ep


def _validate_optional(ep: dict[str, np.ndarray], length: int) -> None:
    """Shapes and dtypes of the optional keys (in place: state to float32, frame to int32)."""
    if "state" in ep:
        if ep["state"].ndim != 2 or ep["state"].shape[0] != length:
            raise ValueError(f"state must have shape ({length}, S), got {ep['state'].shape}")
        if not np.issubdtype(ep["state"].dtype, np.floating):
            raise ValueError(f"state must be a float array, got {ep['state'].dtype}")
        ep["state"] = ep["state"].astype(np.float32, copy=False)
    if ("video" in ep) != ("frame" in ep):
        raise ValueError("video and frame go together: an episode has both or neither")
    if "video" in ep:
        for key in ("video", "frame"):
            if ep[key].shape != (length,):
                raise ValueError(f"{key} must have shape ({length},), got {ep[key].shape}")
        if ep["video"].dtype.kind != "U":
            raise ValueError(f"video must be a str array, got {ep['video'].dtype}")
        if not np.issubdtype(ep["frame"].dtype, np.integer):
            raise ValueError(f"frame must be an int array, got {ep['frame'].dtype}")
        ep["frame"] = ep["frame"].astype(np.int32, copy=False)


def save_episode(path: str | Path, episode: dict[str, np.ndarray]) -> Path:
    """Validate and write one episode as an uncompressed `.npz`, atomically (never half-written)."""
    ep = validate_episode(episode)
    path = Path(path)
    with atomic_open(path) as f:
        np.savez(f, **ep)
    return path


def load_episode(path: str | Path) -> dict[str, np.ndarray]:
    """Read and validate one episode file; raises ValueError if it is torn, corrupt or malformed."""
    try:
        with np.load(path, allow_pickle=False) as data:
            episode = {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as e:
        raise ValueError(f"cannot read episode file {path}: {e}") from e
    return validate_episode(episode)


class EpisodeReplay:
    """Episodes on disk plus a RAM cache of the newest `capacity_frames` frames, sampled as (B, T) windows.

    `add_episode` saves a file and caches the episode; `load` refills the cache from the folder (call it when
    resuming). Sampling is uniform over cached episodes at least `length` long, then uniform over the start
    of the window inside the chosen episode; a window never crosses an episode boundary.
    """

    def __init__(self, directory: str | Path, capacity_frames: int = 1_000_000, seed: int = 0):
        if capacity_frames < 1:
            raise ValueError(f"capacity_frames must be positive, got {capacity_frames}")
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.capacity_frames = int(capacity_frames)
        self._rng = np.random.default_rng(seed)
        self._episodes: list[dict[str, np.ndarray]] = []  # oldest first
        self._lengths: list[int] = []
        self._num_frames = 0
        self._count_files()

    # ----------------------------------------------------------------------------------------------- state
    @property
    def num_episodes(self) -> int:
        """Episodes in the RAM cache."""
        return len(self._episodes)

    @property
    def num_frames(self) -> int:
        """Frames (time steps) in the RAM cache."""
        return self._num_frames

    def bytes_per_frame(self) -> float:
        """RAM bytes of all cached arrays per cached frame (0 when empty)."""
        if not self._num_frames:
            return 0.0
        total = sum(arr.nbytes for ep in self._episodes for arr in ep.values())
        return total / self._num_frames

    def has_sequences(self, length: int) -> bool:
        """True when some cached episode is at least `length` steps long, i.e. `sample(_, length)` can run."""
        return any(n >= length for n in self._lengths)

    def __len__(self) -> int:
        return self._num_frames

    def __repr__(self) -> str:
        return (f"EpisodeReplay({str(self.directory)!r}, episodes={self.num_episodes}, "
                f"frames={self.num_frames}/{self.capacity_frames}, on_disk={self.total_episodes})")

    # ------------------------------------------------------------------------------------------- writing
    def add_episode(self, episode: dict[str, np.ndarray]) -> Path:
        """Save the episode atomically, cache it, drop the oldest cached episodes beyond capacity."""
        ep = validate_episode(episode)
        self._check_compatible(ep)
        # Own copies: the caller may reuse its buffers, and a view would pin a larger array in RAM.
        ep = {k: np.array(v, copy=True) for k, v in ep.items()}
        length = len(ep["obs"])
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        path = self.directory / f"{stamp}-{self._next_index:06d}-{length}.npz"
        save_episode(path, ep)
        self._next_index += 1
        self.total_episodes += 1
        self.total_frames += length
        self._append(ep)
        self._evict()
        return path

    def set_aside(self, first_index: int, folder: str) -> list[Path]:
        """Move the episode files numbered `first_index` or later into the subfolder `folder`; returns their paths.

        A resumed run calls it with the checkpoint's episode count before `load`: episodes finished after the
        checkpoint would otherwise be trained on beside the ones the run collects again for the same env steps.
        The files are kept (never loaded again), and numbering continues from `first_index`.
        """
        later = [p for p in self._episode_files() if self._index_of(p) >= first_index]
        if not later:
            return []
        target = self.directory / folder
        target.mkdir(parents=True, exist_ok=True)
        moved = []
        for path in later:
            moved.append(target / path.name)
            path.replace(moved[-1])
        self._count_files()
        return moved

    @property
    def next_index(self) -> int:
        """The index the next added episode's file gets (saved with a checkpoint: what `set_aside` keeps)."""
        return self._next_index

    # ------------------------------------------------------------------------------------------- reading
    def load(self, select: Callable[[int], bool] | None = None) -> int:
        """Refill the cache from the folder's episode files, newest first, within capacity; returns the count.

        `select`: only the files whose episode index (see `episode_indices`) it accepts, e.g. one side of a
        split into training and held-out episodes. Torn or corrupt files are skipped with a warning naming
        them; leftover temporary files from an interrupted write are ignored (with one warning).
        """
        leftovers = sorted(p.name for p in self.directory.iterdir() if is_temporary(p))
        if leftovers:
            warnings.warn(f"ignoring {len(leftovers)} temporary file(s) left by an interrupted write in "
                          f"{self.directory}: {', '.join(leftovers[:5])}", stacklevel=2)
        self._episodes, self._lengths, self._num_frames = [], [], 0
        newest_first: list[dict[str, np.ndarray]] = []
        frames = 0
        for path in reversed(self._episode_files()):
            if select is not None and not select(self._index_of(path)):
                continue
            known = self._length_of(path)
            if newest_first and known is not None and frames + known > self.capacity_frames:
                break
            try:
                ep = load_episode(path)
                self._check_compatible(ep, newest_first[0] if newest_first else None)
            except ValueError as e:
                warnings.warn(f"skipping episode file {path}: {e}", stacklevel=2)
                continue
            if newest_first and frames + len(ep["obs"]) > self.capacity_frames:
                break
            newest_first.append(ep)
            frames += len(ep["obs"])
        for ep in reversed(newest_first):
            self._append(ep)
        return len(newest_first)

    def episode_indices(self) -> list[int]:
        """The indices of the folder's episode files, oldest first (the numbers `load(select=...)` sees)."""
        return [self._index_of(p) for p in self._episode_files()]

    def episodes(self) -> list[dict[str, np.ndarray]]:
        """The cached episodes, oldest first (the arrays themselves: do not modify them)."""
        return list(self._episodes)

    def reseed(self, seed: int) -> None:
        """Restart the sampling stream: the next samples are those of a fresh replay made with `seed`."""
        self._rng = np.random.default_rng(seed)

    @property
    def sampling_state(self) -> dict:
        """Where the sampling stream is (its generator's state): saved with a checkpoint, set to continue it."""
        return self._rng.bit_generator.state

    @sampling_state.setter
    def sampling_state(self, state: dict) -> None:
        self._rng.bit_generator.state = state

    def sample(self, batch_size: int, length: int, keys: tuple[str, ...] = KEYS) -> dict[str, np.ndarray]:
        """Return `batch_size` windows of `length` consecutive steps, each from one episode: arrays (B, T, ...).

        `keys`: which arrays; the optional ones (e.g. `state`) must be in every cached episode.
        """
        if batch_size < 1 or length < 1:
            raise ValueError(f"batch_size and length must be positive, got {batch_size}, {length}")
        if not self._episodes:
            raise ValueError("cannot sample: the replay cache is empty")
        lengths = np.asarray(self._lengths)
        eligible = np.flatnonzero(lengths >= length)
        if not len(eligible):
            raise ValueError(f"cannot sample windows of length {length}: the longest cached episode has "
                             f"{lengths.max()} steps")
        chosen = eligible[self._rng.integers(len(eligible), size=batch_size)]
        starts = self._rng.integers(0, lengths[chosen] - length + 1)  # per-window upper bound
        first = self._episodes[chosen[0]]
        absent = sorted({k for e in chosen for k in keys if k not in self._episodes[e]})
        if absent:
            raise ValueError(f"cannot sample {absent}: some cached episodes do not have them")
        batch = {k: np.empty((batch_size, length) + first[k].shape[1:], first[k].dtype) for k in keys}
        for b, (e, s) in enumerate(zip(chosen, starts)):
            ep = self._episodes[e]
            for k, out in batch.items():
                out[b] = ep[k][s:s + length]  # one copy of the window, never of the episode
        return batch

    # ------------------------------------------------------------------------------------------- helpers
    def _append(self, ep: dict[str, np.ndarray]) -> None:
        self._episodes.append(ep)
        self._lengths.append(len(ep["obs"]))
        self._num_frames += len(ep["obs"])

    def _evict(self) -> None:
        # Keep at least the newest episode, even if it alone is longer than the capacity.
        drop = 0
        while self._num_frames > self.capacity_frames and drop < len(self._episodes) - 1:
            self._num_frames -= self._lengths[drop]
            drop += 1
        if drop:
            del self._episodes[:drop]
            del self._lengths[:drop]

    def _check_compatible(self, ep: dict[str, np.ndarray], ref: dict[str, np.ndarray] | None = None) -> None:
        ref = ref if ref is not None else (self._episodes[-1] if self._episodes else None)
        if ref is None:
            return
        for key in ("obs", "action"):
            if ep[key].shape[1:] != ref[key].shape[1:]:
                raise ValueError(f"{key} shape per step {ep[key].shape[1:]} differs from the cached "
                                 f"episodes' {ref[key].shape[1:]}")

    def _count_files(self) -> None:
        # Counters over the folder, so a new instance on an old folder continues its numbering.
        files = self._episode_files()
        self._next_index = 1 + max((self._index_of(p) for p in files), default=-1)
        self.total_episodes = len(files)
        self.total_frames = sum(self._length_of(p) or 0 for p in files)

    def _episode_files(self) -> list[Path]:
        """Episode files, oldest first (names sort by age; temporary and hidden files excluded)."""
        return sorted((p for p in self.directory.glob("*.npz") if not p.name.startswith(".")),
                      key=lambda p: p.name)

    @staticmethod
    def _index_of(path: Path) -> int:
        match = _NAME.match(path.name)
        return int(match["index"]) if match else -1

    @staticmethod
    def _length_of(path: Path) -> int | None:
        match = _NAME.match(path.name)
        return int(match["length"]) if match else None
