"""Background sources: video files, frame folders, builtin; splits, cache, and every bad-input error."""

from __future__ import annotations

import warnings

import cv2
import numpy as np
import pytest

from btrl.envs import backgrounds as bg
from btrl.errors import ConfigError


def write_video(path, colors, size=(32, 24), fourcc="mp4v"):
    """A small video whose frame t is filled with colors[t] (RGB)."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 10, size)
    assert writer.isOpened(), f"OpenCV cannot write {fourcc}"
    for color in colors:
        writer.write(np.full((size[1], size[0], 3), color[::-1], np.uint8))
    writer.release()


def write_frames(folder, colors, ext="png", size=(20, 16)):
    """A frame folder: 000000.<ext>, 000001.<ext>, ... filled with colors[t] (RGB)."""
    folder.mkdir(parents=True, exist_ok=True)
    for t, color in enumerate(colors):
        image = np.full((size[1], size[0], 3), color[::-1], np.uint8)
        assert cv2.imwrite(str(folder / f"{t:06d}.{ext}"), image)


RED, GREEN, BLUE, GRAY = (200, 30, 30), (30, 200, 30), (30, 30, 200), (128, 128, 128)


def test_video_files_mp4v_and_mjpg(tmp_path):
    write_video(tmp_path / "a.mp4", [RED] * 6, fourcc="mp4v")
    (tmp_path / "sub").mkdir()
    write_video(tmp_path / "sub" / "b.avi", [GREEN] * 4 + [BLUE] * 4, fourcc="MJPG")
    source = bg.VideoFiles(tmp_path)
    assert source.ids == ["a.mp4", "sub/b.avi"]
    a = source.read("a.mp4", 16, 100)
    b = source.read("sub/b.avi", 16, 100)
    assert a.shape == (6, 16, 16, 3) and a.dtype == np.uint8
    assert b.shape == (8, 16, 16, 3)
    assert np.abs(a.mean((0, 1, 2)) - RED).max() < 20  # RGB order, lossy codec
    assert np.abs(b[-1].mean((0, 1)) - BLUE).max() < 20
    assert source.read("sub/b.avi", 16, 3).shape[0] == 3  # max_frames caps decoding
    assert sorted(source.split_of.values()) == ["eval", "train"]


def test_frame_folders_recursive_and_sorted(tmp_path):
    write_frames(tmp_path / "Data/VID/train/a/seq1", [RED, GREEN, BLUE], ext="JPEG")  # ILSVRC layout
    write_frames(tmp_path / "JPEGImages/480p/bear", [GRAY, RED])  # DAVIS layout
    source = bg.FrameFolders(tmp_path)
    assert source.ids == ["Data/VID/train/a/seq1", "JPEGImages/480p/bear"]
    frames = source.read("Data/VID/train/a/seq1", 8, 100)
    assert frames.shape == (3, 8, 8, 3)
    assert [int(np.argmax(f.mean((0, 1)))) for f in frames] == [0, 1, 2]  # sorted by name
    assert bg.get_source(tmp_path).ids == source.ids  # auto-detected as frame folders


def test_builtin_sources_and_fixed_split():
    source = bg.get_source("builtin")
    train, evaluation = source.videos("train"), source.videos("eval")
    assert train and evaluation and not set(train) & set(evaluation)
    assert {"bikes", "astronaut"} <= set(train) and {"carphone_pristine", "rocket"} <= set(evaluation)
    clip = source.read("carphone_distorted", 16, 5)
    assert clip.shape == (5, 16, 16, 3) and clip.std() > 5
    pan = source.read("rocket", 16, 40)
    assert pan.shape == (40, 16, 16, 3)
    assert np.abs(pan[0].astype(int) - pan[20]).mean() > 2  # the camera moves
    assert bg.list_videos("builtin", "eval") == evaluation


def test_unreadable_file_is_skipped_with_a_warning(tmp_path):
    write_video(tmp_path / "good.mp4", [RED] * 3)
    write_video(tmp_path / "good2.avi", [GREEN] * 3, fourcc="MJPG")
    (tmp_path / "broken.mp4").write_bytes(b"not a video at all" * 10)
    with pytest.warns(UserWarning, match="broken.mp4"):
        source = bg.VideoFiles(tmp_path)
    assert source.ids == ["good.mp4", "good2.avi"]


def test_frame_folder_with_a_corrupt_first_frame_is_skipped(tmp_path):
    write_frames(tmp_path / "ok", [RED, GREEN])
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "000000.jpg").write_bytes(b"garbage")
    with pytest.warns(UserWarning, match="bad"):
        assert bg.FrameFolders(tmp_path).ids == ["ok"]


@pytest.mark.parametrize("case", ["missing", "file", "empty", "no_media", "only_broken", "no_frames"])
def test_bad_folders_raise_config_error(tmp_path, case):
    target = tmp_path / "bg"
    match = "bg"
    if case == "file":
        target.write_text("x")
        match = "not a folder"
    elif case == "empty":
        target.mkdir()
        match = "no frame folders"
    elif case == "no_media":
        target.mkdir()
        (target / "readme.txt").write_text("hello")
        match = "no frame folders"
    elif case == "only_broken":
        target.mkdir()
        (target / "broken.mkv").write_bytes(b"\x00" * 100)
        match = "broken.mkv"
    elif case == "no_frames":
        (target / "seq").mkdir(parents=True)
        (target / "seq" / "0.png").write_bytes(b"not png")
        match = "< 1 frame"
    else:
        match = "does not exist"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning when nothing usable remains: an error instead
        with pytest.raises(ConfigError, match=match):
            bg.get_source(target)


def test_split_errors(tmp_path):
    write_frames(tmp_path / "only", [RED])
    source = bg.FrameFolders(tmp_path)
    with pytest.raises(ConfigError, match="no (train|eval) videos"):
        source.videos("eval" if source.split_of["only"] == "train" else "train")
    with pytest.raises(ConfigError, match="unknown split 'evl'.*did you mean: eval"):
        source.videos("evl")


def test_splits_are_disjoint_deterministic_and_never_empty():
    ids = [f"video_{i:03d}" for i in range(40)]
    split = bg.assign_splits(ids)
    assert split == bg.assign_splits(list(reversed(ids)))
    train = {i for i in ids if split[i] == "train"}
    evaluation = {i for i in ids if split[i] == "eval"}
    assert train.isdisjoint(evaluation) and train | evaluation == set(ids)
    assert 4 <= len(evaluation) <= 16  # about EVAL_FRACTION
    for n in range(2, 8):  # the guarantee: each split gets one once there are two videos
        assert set(bg.assign_splits(ids[:n]).values()) == {"train", "eval"}


def test_cache_shares_frames_and_respects_the_bound(tmp_path):
    write_frames(tmp_path / "a", [RED] * 10)
    write_frames(tmp_path / "b", [BLUE] * 10)
    source = bg.FrameFolders(tmp_path)
    video = source.videos("train")[0]
    first = bg.load_frames(source, video, "train", 8, False, cache_mb=512)
    assert bg.load_frames(source, video, "train", 8, False, cache_mb=512) is first  # shared
    assert first.shape == (10, 8, 8, 3) and not first.flags.writeable
    capped = bg.load_frames(source, video, "train", 8, False, cache_mb=3 * 8 * 8 * 3 / 2 ** 20)
    assert capped.shape[0] == 3  # cache_mb caps frames per video
    gray = bg.load_frames(source, video, "train", 8, True, cache_mb=512)
    assert gray.shape == (10, 8, 8, 1)
    assert bg.frames_per_video(1000, 64, 3, 512) == 512 * 2 ** 20 // (1000 * 64 * 64 * 3)


def test_a_parent_folder_skips_runs_hidden_folders_and_virtual_environments(tmp_path, capfd):
    # As `background.source=<project folder>`: only clips/ is footage.
    (tmp_path / "clips" / "deeper").mkdir(parents=True)
    write_video(tmp_path / "clips" / "a.mp4", [RED] * 4)
    write_video(tmp_path / "clips" / "b.mp4", [GREEN] * 4)
    write_video(tmp_path / "clips" / "deeper" / "c.mp4", [BLUE] * 4)
    agents_own = {"runs/r1": ".hydra", "runs/r2": "checkpoints", ".venv": None, "env/lib/site-packages": None,
                  ".cache": None, "py": None}
    for folder, marker in agents_own.items():
        (tmp_path / folder / "eval").mkdir(parents=True)
        write_video(tmp_path / folder / "eval" / "step1.mp4", [GRAY] * 4)
        if marker:
            (tmp_path / folder / marker).mkdir()
    (tmp_path / "runs" / "r2" / "metrics.jsonl").write_text("{}\n")
    (tmp_path / ".venv" / "pyvenv.cfg").write_text("home = /usr\n")
    (tmp_path / "py" / "pyvenv.cfg").write_text("home = /usr\n")  # a venv by its marker, whatever its name
    capfd.readouterr()
    source = bg.VideoFiles(tmp_path)
    assert source.ids == ["clips/a.mp4", "clips/b.mp4", "clips/deeper/c.mp4"]
    note = capfd.readouterr().err.strip()
    assert note.count("\n") == 0 and note.startswith(f"btrl: background {tmp_path}: 3 video files (")
    n_train, n_eval = (sum(source.split_of[i] == s for i in source.ids) for s in ("train", "eval"))
    assert f"({n_train} train, {n_eval} eval) from clips (3)" in note
    assert "not searched: " in note
    for skipped in ("2 run directories (runs/r1, runs/r2)", "2 hidden folders (.cache, .venv)",
                    "2 virtual environments (env/lib/site-packages, py)"):
        assert skipped in note, note
    assert bg._video_files(tmp_path) == [tmp_path / "clips" / n for n in ("a.mp4", "b.mp4", "deeper/c.mp4")]


def test_probing_a_corrupt_video_prints_nothing_on_the_stderr_descriptor(tmp_path, capfd):
    write_video(tmp_path / "good.mp4", [RED] * 6)
    data = (tmp_path / "good.mp4").read_bytes()
    (tmp_path / "cut.mp4").write_bytes(data[:len(data) // 2])  # mp4v keeps its moov atom at the end: cut off
    capfd.readouterr()
    assert bg._probe_video(tmp_path / "cut.mp4") == "no decoder opens it"
    assert capfd.readouterr().err == ""  # not FFmpeg's "moov atom not found"
    import sys

    print("after", file=sys.stderr)  # and the descriptor works again
    assert capfd.readouterr().err == "after\n"
