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


# ------------------------------------------------------------------------ the actor's annealed rate
class _BatchReplay(_Replay):
    def sample(self, batch_size: int, length: int) -> dict:
        from test_behavior import _batch
        return {k: v.numpy() for k, v in _batch(batch_size, length).items()}


class _Loggers:
    def __init__(self) -> None:
        self.scalars: list[dict] = []

    def log_scalars(self, scalars: dict, step: int) -> None:
        self.scalars.append(dict(scalars))

    def log_image(self, tag: str, image, step: int) -> None:
        pass


def _annealing_trainer(**trainer_kwargs):
    from test_behavior import _tiny_agent

    from btrl.agent import Agent

    tiny = _tiny_agent()
    agent = Agent(tiny.world_model, tiny.behavior, model_lr=6e-4, actor_lr=3e-4, critic_lr=1e-3, actor_lr_end=3e-5)
    trainer = Trainer(device="cpu", **trainer_kwargs)
    trainer.agent, trainer.replay, trainer.loggers = agent, _BatchReplay(), _Loggers()
    trainer.optimizers = agent.configure_optimizers()
    return trainer


def _rates(trainer: Trainer) -> dict[str, float]:
    return {name: spec.optimizer.param_groups[0]["lr"] for name, spec in trainer.optimizers.items()}


def test_the_actor_rate_falls_linearly_to_its_end_at_the_runs_last_update() -> None:
    schedule = dict(steps=5000, prefill=1000, train_every=500, train_ratio=0.1, pretrain=7)
    trainer = _annealing_trainer(**schedule)
    last = _updates_by_step(Trainer(device="cpu", **schedule), 5000)[5000]
    assert trainer.total_updates == last == 457  # the schedule's own count, pretraining included
    for step, actor_lr in [(0, 3e-4), (228, 3e-4 + (3e-5 - 3e-4) * 228 / 456), (456, 3e-5), (600, 3e-5)]:
        trainer.update_step = step
        trainer._anneal_learning_rates()
        rates = _rates(trainer)
        assert rates["actor"] == pytest.approx(actor_lr, rel=1e-9)
        assert rates["model"] == 6e-4 and rates["critic"] == 1e-3  # only the actor anneals


def test_updates_step_the_actor_with_the_annealed_rate_and_log_it() -> None:
    trainer = _annealing_trainer(steps=1200, prefill=1000, train_every=100, train_ratio=0.01, log_every=2,
                                 batch_size=2, batch_length=4)
    assert trainer.total_updates == 3
    logged = []
    for _ in range(3):
        trainer.update()
        logged.append(_rates(trainer)["actor"])
    # Set before each update's step: 3e-4 at the first, half-way at the second, the end at the last.
    assert logged == pytest.approx([3e-4, 1.65e-4, 3e-5], rel=1e-9)
    lr_logs = [s["train/lr_actor"] for s in trainer.loggers.scalars if "train/lr_actor" in s]
    assert lr_logs == pytest.approx([1.65e-4], rel=1e-6)  # logged at update 2 (log_every=2)


def test_a_resumed_run_continues_the_same_rate() -> None:
    first = _annealing_trainer(steps=5000, prefill=1000, train_every=500, train_ratio=0.1)
    first.update_step = 300
    first._anneal_learning_rates()
    resumed = _annealing_trainer(steps=5000, prefill=1000, train_every=500, train_ratio=0.1)
    resumed.update_step = 300
    resumed.optimizers["actor"].optimizer.load_state_dict(first.optimizers["actor"].optimizer.state_dict())
    resumed._anneal_learning_rates()
    assert _rates(resumed)["actor"] == _rates(first)["actor"] < 3e-4


@pytest.mark.parametrize("bad", [0, -1e-5])
def test_a_bad_actor_rate_end_is_refused(bad) -> None:
    from test_behavior import _tiny_agent

    from btrl.agent import Agent

    tiny = _tiny_agent()
    with pytest.raises(ConfigError, match="agent.actor_lr_end must be positive"):
        Agent(tiny.world_model, tiny.behavior, actor_lr_end=bad)
