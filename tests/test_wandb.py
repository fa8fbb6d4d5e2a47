"""logger=wandb: Weights & Biases gets the scalars, images and videos TensorBoard gets (W&B's offline mode)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from wandb.proto import wandb_internal_pb2

from cli import cli_env, read_metrics, train

pytestmark = pytest.mark.slow
BLOCK = 32 * 1024  # the .wandb file is a LevelDB-style log: 32 KiB blocks of checksummed chunks


def wandb_records(path: Path) -> Iterator[wandb_internal_pb2.Record]:
    """Every record of an offline run's `run-<id>.wandb` file."""
    data = path.read_bytes()
    assert data[:4] == b":W&B", data[:8]
    pos, pending = 7, b""  # header: ':W&B', magic (2 bytes), version (1 byte)
    while pos + 7 <= len(data):
        left = BLOCK - pos % BLOCK
        if left < 7:  # a block's tail too short for a chunk header is padding
            pos += left
            continue
        length, kind = int.from_bytes(data[pos + 4:pos + 6], "little"), data[pos + 6]
        if kind == 0:  # zero padding up to the block's end
            pos += left
            continue
        pending += data[pos + 7:pos + 7 + length]
        pos += 7 + length
        if kind in (1, 4):  # a full record, or the last chunk of one
            record = wandb_internal_pb2.Record()
            record.ParseFromString(pending)
            pending = b""
            yield record


def history(path: Path) -> list[dict[str, str]]:
    rows = []
    for record in wandb_records(path):
        if record.WhichOneof("record_type") == "history":
            rows.append({item.key or "/".join(item.nested_key): item.value_json for item in record.history.item})
    return rows


def test_offline_wandb_run_has_the_scalars_images_and_videos(tmp_path):
    run_dir = tmp_path / "run"
    env = dict(cli_env(), WANDB_MODE="offline", WANDB_SILENT="true")
    train("experiment=smoke", "logger=wandb", "trainer.steps=200", "callbacks.evaluate.every=200",
          "callbacks.log_video.every=200", f"hydra.run.dir={run_dir}", env=env, timeout=420)
    run_id = (run_dir / "wandb_id").read_text().strip()
    (offline,) = (run_dir / "wandb").glob(f"offline-run-*-{run_id}")
    rows = history(offline / f"run-{run_id}.wandb")
    logged = {key for row in rows for key in row}
    assert {"train/return", "eval/return", "loss/model", "loss/actor", "env/fps", "env_step"} <= logged, logged
    # The same numbers as metrics.jsonl, against env steps.
    (evaluation,) = [m for m in read_metrics(run_dir) if "eval/return" in m]
    (row,) = [r for r in rows if "eval/return" in r]
    assert float(row["eval/return"]) == pytest.approx(evaluation["eval/return"])
    assert int(float(row["env_step"])) == evaluation["step"] == 200
    # Images (BTRL's cross-correlation) and the evaluation video, as media files of the run.
    assert list((offline / "files" / "media" / "images").rglob("cross_correlation*.png"))
    assert list((offline / "files" / "media" / "videos" / "eval").glob("episode*.gif"))


def test_wandb_missing_is_one_line(tmp_path, monkeypatch):
    import importlib.util

    from btrl.config_checks import check_overrides, validate
    from btrl.errors import ConfigError

    cfg = check_overrides(["experiment=smoke", "logger=wandb"])
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a))
    with pytest.raises(ConfigError, match=r"logger=wandb needs the wandb package: pip install 'btrl\[wandb\]'"):
        validate(cfg)
