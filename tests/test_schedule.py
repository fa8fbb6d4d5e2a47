"""The Trainer's update schedule in env frames: first burst after prefill, train_ratio after, pretrain on top."""

from __future__ import annotations

import pytest

from btrl.errors import ConfigError
from btrl.trainer import Trainer


class _Replay:
    def has_sequences(self, length: int) -> bool:
        return True


def _updates_by_step(trainer: Trainer, steps: int, frames_per_step: int = 2) -> dict[int, int]:
    """Drive the schedule alone: env_step advances, updates only count."""
    trainer.replay, trainer.frames_per_step, trainer.should_stop = _Replay(), frames_per_step, False

    def update() -> None:
        trainer.update_step += 1
    trainer.update = update  # type: ignore[method-assign]
    seen = {}
    while trainer.env_step < steps:
        trainer.env_step += frames_per_step
        if trainer._updates_due_now():
            trainer._train_burst()
        seen[trainer.env_step] = trainer.update_step
    return seen


@pytest.mark.parametrize("pretrain", [0, 37])
def test_updates_follow_the_ratio_after_prefill_plus_pretrain(pretrain: int) -> None:
    trainer = Trainer(steps=5000, prefill=1000, train_every=500, train_ratio=0.1, pretrain=pretrain,
                      device="cpu")
    seen = _updates_by_step(trainer, 5000)
    assert seen[998] == 0  # nothing during prefill
    assert seen[1000] == 50 + pretrain  # the first burst: one train_every's worth, plus pretraining
    assert seen[1498] == 50 + pretrain  # bursts only every train_every frames
    assert seen[1500] == 100 + pretrain
    assert seen[5000] == 450 + pretrain  # 0.1 per env frame since prefill, plus the first burst


def test_a_resumed_schedule_owes_what_an_unbroken_one_did() -> None:
    unbroken = _updates_by_step(Trainer(prefill=1000, train_every=500, pretrain=20, device="cpu"), 3000)
    first = Trainer(prefill=1000, train_every=500, pretrain=20, device="cpu")
    _updates_by_step(first, 1800)
    resumed = Trainer(prefill=1000, train_every=500, pretrain=20, device="cpu")
    resumed.env_step, resumed.update_step = first.env_step, first.update_step
    assert _updates_by_step(resumed, 3000)[3000] == unbroken[3000]


@pytest.mark.parametrize("bad", [-1, 1.5, True])
def test_bad_pretrain_is_refused(bad) -> None:
    with pytest.raises(ConfigError, match="trainer.pretrain"):
        Trainer(pretrain=bad, device="cpu")
