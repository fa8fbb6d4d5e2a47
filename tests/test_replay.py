"""EpisodeReplay: files survive a restart, windows stay inside one episode, capacity, corrupt files, RAM."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from btrl.replay import EpisodeReplay, load_episode, save_episode
from btrl.utils.io import atomic_open, atomic_write_bytes, is_temporary

H = W = 8
A = 2


def make_episode(episode_id: int, steps: int, size: int = H, terminal: bool = False) -> dict[str, np.ndarray]:
    """Episode whose pixels hold its id and whose rewards hold the time step, so windows can be traced."""
    length = steps + 1
    obs = np.full((length, size, size, 3), episode_id, np.uint8)
    action = np.zeros((length, A), np.float32)
    action[1:] = np.linspace(-1, 1, steps * A, dtype=np.float32).reshape(steps, A)
    is_first = np.zeros(length, bool)
    is_first[0] = True
    is_terminal = np.zeros(length, bool)
    is_terminal[-1] = terminal
    return {"obs": obs, "action": action, "reward": np.arange(length, dtype=np.float32),
            "is_first": is_first, "is_terminal": is_terminal}


def test_save_reload_sample_shapes_and_dtypes(tmp_path):
    replay = EpisodeReplay(tmp_path, seed=0)
    paths = [replay.add_episode(make_episode(i, 10 + i)) for i in range(3)]
    assert [p.name for p in sorted(tmp_path.glob("*.npz"))] == [p.name for p in paths]
    assert paths[1].name.endswith("-000001-12.npz")
    assert (replay.num_episodes, replay.num_frames) == (3, 11 + 12 + 13)

    resumed = EpisodeReplay(tmp_path, seed=0)
    assert resumed.num_episodes == 0 and resumed.total_episodes == 3 and resumed.total_frames == 36
    assert resumed.load() == 3
    assert (resumed.num_episodes, resumed.num_frames) == (3, 36)
    batch = resumed.sample(4, 5)
    assert set(batch) == {"obs", "action", "reward", "is_first", "is_terminal"}
    assert batch["obs"].shape == (4, 5, H, W, 3) and batch["obs"].dtype == np.uint8
    assert batch["action"].shape == (4, 5, A) and batch["action"].dtype == np.float32
    assert batch["reward"].shape == (4, 5) and batch["reward"].dtype == np.float32
    assert batch["is_first"].dtype == bool and batch["is_terminal"].dtype == bool
    # The next file continues the folder's numbering.
    assert resumed.add_episode(make_episode(9, 4)).name.split("-")[1] == "000003"


def test_sampling_is_deterministic_given_seed(tmp_path):
    def draw(seed):
        replay = EpisodeReplay(tmp_path / str(seed), seed=seed)
        for i in range(4):
            replay.add_episode(make_episode(i, 20))
        return replay.sample(8, 6)

    a, b, c = draw(1), draw(1), draw(2)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not np.array_equal(a["reward"], c["reward"])


def test_reseed_restarts_the_sampling_stream(tmp_path):
    replay = EpisodeReplay(tmp_path, seed=3)
    for i in range(4):
        replay.add_episode(make_episode(i, 20))
    first = [replay.sample(8, 6) for _ in range(2)]
    replay.reseed(3)
    again = [replay.sample(8, 6) for _ in range(2)]
    for a, b in zip(first, again):
        assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not np.array_equal(first[0]["reward"], first[1]["reward"])


def test_windows_stay_inside_one_episode_and_are_contiguous(tmp_path):
    replay = EpisodeReplay(tmp_path, seed=3)
    lengths = {i: 5 + 3 * i for i in range(6)}  # 6..21 frames
    for i, steps in lengths.items():
        replay.add_episode(make_episode(i, steps))
    batch = replay.sample(256, 6)
    ids = batch["obs"][:, :, 0, 0, 0]  # (B, T)
    assert (ids == ids[:, :1]).all(), "a window mixes episodes"
    assert (batch["obs"] == ids[:, :, None, None, None]).all()
    steps = batch["reward"]
    assert (np.diff(steps, axis=1) == 1).all(), "a window is not contiguous"
    assert (steps[:, -1] <= np.array([lengths[i] for i in ids[:, 0]])).all()
    assert (batch["is_first"] == (steps == 0)).all()
    # Every episode long enough is drawn, and both ends of an episode can be reached.
    assert set(np.unique(ids)) == set(lengths)
    assert (steps[:, 0] == 0).any() and (steps[:, -1] == [lengths[i] for i in ids[:, 0]]).any()


def test_short_episodes_are_never_sampled_and_error_names_longest(tmp_path):
    replay = EpisodeReplay(tmp_path)
    assert not replay.has_sequences(1)
    replay.add_episode(make_episode(1, 3))  # 4 frames
    replay.add_episode(make_episode(2, 9))  # 10 frames
    assert replay.has_sequences(10) and not replay.has_sequences(11)
    assert (replay.sample(64, 5)["obs"][:, 0, 0, 0, 0] == 2).all()
    with pytest.raises(ValueError, match="longest cached episode has 10"):
        replay.sample(2, 11)


def test_capacity_evicts_oldest_first_and_load_keeps_newest(tmp_path):
    replay = EpisodeReplay(tmp_path, capacity_frames=25)
    for i in range(5):  # 11 frames each
        replay.add_episode(make_episode(i, 10))
        assert replay.num_frames <= 25
    assert replay.num_episodes == 2
    assert set(np.unique(replay.sample(64, 3)["obs"])) == {3, 4}
    assert len(list(tmp_path.glob("*.npz"))) == 5 and replay.total_episodes == 5  # files stay on disk

    resumed = EpisodeReplay(tmp_path, capacity_frames=25)
    assert resumed.load() == 2
    assert set(np.unique(resumed.sample(64, 3)["obs"])) == {3, 4}
    everything = EpisodeReplay(tmp_path, capacity_frames=1000)
    assert everything.load() == 5 and everything.num_frames == 55


def test_load_select_reads_one_side_of_a_split(tmp_path):
    writer = EpisodeReplay(tmp_path)
    for i in range(6):
        writer.add_episode(make_episode(i, 10))
    assert writer.episode_indices() == list(range(6))
    held_out = EpisodeReplay(tmp_path, capacity_frames=1000)
    assert held_out.load(select=lambda i: i % 3 == 2) == 2
    assert set(np.unique(held_out.sample(64, 3)["obs"])) == {2, 5}
    training = EpisodeReplay(tmp_path, capacity_frames=22)  # capacity counts the selected episodes only
    assert training.load(select=lambda i: i % 3 != 2) == 2
    assert set(np.unique(training.sample(64, 3)["obs"])) == {3, 4}


def test_an_episode_longer_than_capacity_is_still_kept(tmp_path):
    replay = EpisodeReplay(tmp_path, capacity_frames=5)
    replay.add_episode(make_episode(0, 3))
    replay.add_episode(make_episode(1, 9))
    assert replay.num_episodes == 1 and replay.sample(1, 10)["obs"][0, 0, 0, 0, 0] == 1


def test_corrupt_and_temporary_files_are_skipped_with_warnings(tmp_path):
    replay = EpisodeReplay(tmp_path)
    for i in range(3):
        replay.add_episode(make_episode(i, 6))
    files = sorted(tmp_path.glob("*.npz"))
    torn = files[1].read_bytes()[: files[1].stat().st_size // 2]
    files[1].write_bytes(torn)
    (tmp_path / "19990101T000000-000099-7.npz").write_bytes(b"not a zip file")
    (tmp_path / f".{files[2].name}.123-abcd.tmp").write_bytes(b"half")

    resumed = EpisodeReplay(tmp_path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert resumed.load() == 2
    messages = [str(w.message) for w in caught]
    assert any(files[1].name in m for m in messages)
    assert any("19990101T000000-000099-7.npz" in m for m in messages)
    assert any("temporary" in m and ".tmp" in m for m in messages)
    assert set(np.unique(resumed.sample(32, 4)["obs"])) == {0, 2}


def test_bytes_per_frame_at_64x64(tmp_path):
    replay = EpisodeReplay(tmp_path)
    for i in range(2):
        ep = make_episode(i, 100, size=64)
        ep["action"] = np.zeros((101, 6), np.float64)  # cast to float32 on the way in
        replay.add_episode(ep)
    assert replay.bytes_per_frame() <= 1.1 * 64 * 64 * 3
    resumed = EpisodeReplay(tmp_path)
    resumed.load()
    assert resumed.bytes_per_frame() == pytest.approx(replay.bytes_per_frame())


def test_add_copies_caller_buffers(tmp_path):
    replay = EpisodeReplay(tmp_path)
    ep = make_episode(5, 4)
    replay.add_episode(ep)
    ep["obs"][:] = 0
    assert (replay.sample(1, 5)["obs"] == 5).all()


@pytest.mark.parametrize("change, message", [
    (lambda e: e.pop("reward"), "missing \\['reward'\\]"),
    (lambda e: e.update(extra=np.zeros(5)), "unexpected \\['extra'\\]"),
    (lambda e: e.update(obs=e["obs"].astype(np.float32)), "obs must be uint8"),
    (lambda e: e.update(obs=e["obs"][..., :1]), "obs must have shape"),
    (lambda e: e.update(action=e["action"][:-1]), "action must have shape"),
    (lambda e: e.update(reward=e["reward"].astype(np.int64)), "reward must be a float"),
    (lambda e: e.update(is_first=e["is_first"].astype(np.uint8)), "is_first must be bool"),
    (lambda e: e.update(is_first=np.ones(5, bool)), "is_first must be True at t=0"),
    (lambda e: e.update(is_terminal=np.ones(5, bool)), "is_terminal may only be True at the last"),
])
def test_bad_episodes_raise_clear_errors(tmp_path, change, message):
    ep = make_episode(0, 4)
    change(ep)
    with pytest.raises(ValueError, match=message):
        EpisodeReplay(tmp_path).add_episode(ep)
    assert not list(tmp_path.iterdir())


def test_mismatched_shapes_are_rejected(tmp_path):
    replay = EpisodeReplay(tmp_path)
    replay.add_episode(make_episode(0, 4))
    with pytest.raises(ValueError, match="obs shape per step"):
        replay.add_episode(make_episode(0, 4, size=H + 1))


def test_episode_helpers_round_trip(tmp_path):
    ep = make_episode(7, 5, terminal=True)
    path = save_episode(tmp_path / "ep.npz", ep)
    back = load_episode(path)
    assert all(np.array_equal(back[k], ep[k]) and back[k].dtype == ep[k].dtype for k in ep)
    path.write_bytes(b"garbage")
    with pytest.raises(ValueError, match="cannot read episode file"):
        load_episode(path)


def test_atomic_write_leaves_no_partial_file(tmp_path):
    target = tmp_path / "ckpt.pt"
    atomic_write_bytes(target, b"old")
    with pytest.raises(RuntimeError), atomic_open(target) as f:
        f.write(b"new but")
        raise RuntimeError("crash mid-write")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt.pt"]
    assert is_temporary(tmp_path / ".ckpt.pt.1-ab.tmp") and not is_temporary(target)
