"""The GPU path, checked on a CPU: no host sync in a non-logging update, TF32/cuDNN keys, what ran where
(run.json), cuda:N and its checkpoints and rendering, the compile fallback, the meta device, the GPU's λ-return."""

from __future__ import annotations

import json
import os
import sys
import types
from pathlib import Path

import pytest
import torch

from btrl.trainer import Trainer
from test_behavior import _batch, _tiny_agent

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from gpu_check import CountSyncs  # noqa: E402  the counter `make gpu-check` reports with


def _trainer(behavior: str = "dreamer_v1", **kwargs) -> Trainer:
    from btrl.behavior.dreamer_v3 import DreamerV3Behavior

    trainer = Trainer(device="cpu", log_every=100, **kwargs)
    trainer.agent = _tiny_agent(None if behavior == "dreamer_v1" else DreamerV3Behavior)
    trainer.optimizers = trainer.agent.configure_optimizers()
    trainer.replay = types.SimpleNamespace(sample=lambda b, t: _batch())
    trainer.loggers = types.SimpleNamespace(log_scalars=lambda *a, **k: None)
    return trainer


@pytest.mark.parametrize("behavior, behavior_updates", [("dreamer_v1", 1), ("dreamer_v3", 1), ("dreamer_v3", 2)])
def test_a_non_logging_update_makes_no_host_sync(behavior, behavior_updates):
    trainer = _trainer(behavior, behavior_updates=behavior_updates)
    trainer.update()  # the optimizers' first step creates their state (and may sync once)
    with CountSyncs() as syncs:
        trainer.update()
    assert syncs.count == 0
    assert trainer.skipped_updates == 0 and trainer.update_step == 2


def test_a_counting_mode_sees_the_old_per_update_check():
    """The counter itself works: the `bool()` of a device tensor (the old non-finite check) is one sync."""
    with CountSyncs() as syncs:
        bool(torch.isfinite(torch.ones(3)).all())
    assert syncs.count == 1


def test_a_skipped_update_leaves_parameters_and_adam_state_unchanged():
    trainer = _trainer()
    trainer.update()
    before = {n: p.detach().clone() for n, p in trainer.agent.named_parameters()}
    moments = {n: {k: v.clone() for k, v in s.optimizer.state[s.params[0]].items()}
               for n, s in trainer.optimizers.items()}
    trainer.callbacks = [types.SimpleNamespace(on_before_backward=lambda t, losses: losses.update(
        model=losses["model"] * float("nan")))]
    with CountSyncs() as syncs:
        trainer.update()
    assert syncs.count == 0  # skipped on the device
    assert trainer.skipped_updates == 1 and trainer.nonfinite_streak == 1
    for name, p in trainer.agent.named_parameters():
        assert torch.equal(before[name], p.detach()), name
    for name, spec in trainer.optimizers.items():
        for key, value in spec.optimizer.state[spec.params[0]].items():
            assert torch.equal(moments[name][key], value), (name, key)
    trainer.callbacks = []
    trainer.update()
    assert trainer.nonfinite_streak == 0 and trainer.skipped_updates == 1


def test_the_streak_still_stops_at_exactly_max_nonfinite(tmp_path):
    from btrl.trainer import NonFiniteError

    trainer = _trainer(max_nonfinite=4)
    trainer.run_dir = tmp_path
    trainer.update()
    trainer.callbacks = [types.SimpleNamespace(on_before_backward=lambda t, losses: losses.update(
        actor=losses["actor"] * float("inf")))]
    for _ in range(3):
        trainer.update()
    with pytest.raises(NonFiniteError, match=r"4 updates in a row had non-finite values in loss/actor.*update 4"):
        trainer.update()


# ------------------------------------------------------------------------------------ TF32, cuDNN
def test_tf32_and_cudnn_keys_compose_and_leave_a_cpu_alone():
    from btrl.config_checks import check_overrides, validate
    from btrl.train import _instantiate

    cfg = check_overrides(["experiment=smoke", "trainer.tf32=false", "trainer.cudnn_benchmark=false"])
    validate(cfg)
    assert cfg.trainer.tf32 is False and cfg.trainer.cudnn_benchmark is False
    assert check_overrides(["experiment=smoke"]).trainer.tf32 is True  # on by default
    before = torch.get_float32_matmul_precision(), torch.backends.cudnn.benchmark, torch.backends.cudnn.allow_tf32
    trainer = _instantiate(check_overrides(["experiment=smoke"]).trainer, device="cpu")
    assert trainer.tf32 and trainer.cudnn_benchmark
    assert (torch.get_float32_matmul_precision(), torch.backends.cudnn.benchmark,
            torch.backends.cudnn.allow_tf32) == before


def test_on_cuda_tf32_and_the_autotuner_are_on_unless_turned_off(monkeypatch):
    trainer = Trainer(device="cpu")
    trainer.device = torch.device("cuda")  # what resolve_device gives on a GPU machine
    saved = torch.get_float32_matmul_precision(), torch.backends.cudnn.benchmark, torch.backends.cudnn.allow_tf32
    try:
        trainer._configure_backends()
        assert torch.get_float32_matmul_precision() == "high" and torch.backends.cudnn.benchmark
        trainer.tf32 = trainer.cudnn_benchmark = False
        trainer._configure_backends()
        assert torch.get_float32_matmul_precision() == "highest"
        assert not torch.backends.cudnn.benchmark and not torch.backends.cudnn.allow_tf32
    finally:
        torch.set_float32_matmul_precision(saved[0])
        torch.backends.cudnn.benchmark, torch.backends.cudnn.allow_tf32 = saved[1:]


def test_non_boolean_tf32_is_refused():
    from btrl.errors import ConfigError

    with pytest.raises(ConfigError, match="trainer.tf32 must be true or false"):
        Trainer(device="cpu", tf32="yes")


# ------------------------------------------------------------------------------------ what ran where
@pytest.mark.slow
def test_run_json_and_train_log_say_what_ran_where(tmp_path):
    from cli import train

    train("experiment=smoke", "background=none", "trainer.steps=200", "callbacks.evaluate.every=200",
          f"hydra.run.dir={tmp_path}")
    info = json.loads((tmp_path / "run.json").read_text())
    assert {"objective", "task", "background", "seed"} <= set(info)  # what btrl-plot reads, still there
    assert info["device"] == "cpu" and info["precision"] == "32" and info["torch"] == torch.__version__
    assert {"cuda", "gpu", "gpu_capability", "mujoco_gl", "gl_renderer"} <= set(info)
    assert info["gpu"] is None and info["mujoco_gl"] == "egl"
    assert info["gl_renderer"] and not info["gl_renderer"].startswith("unknown"), info["gl_renderer"]
    log = (tmp_path / "train.log").read_text()
    assert f"hardware: device cpu, precision 32, torch {torch.__version__}" in log
    assert f"gl_renderer {info['gl_renderer']}" in log


# ------------------------------------------------------------------------------------ which GPU (cuda:N)
def _cuda_machine(monkeypatch, gpus: int = 2) -> dict[str, list]:
    """torch.cuda as on a machine with `gpus` GPUs: set_device and the RNG calls recorded, one state per GPU."""
    calls: dict[str, list] = {"set_device": [], "set_rng_state": []}
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: gpus)
    monkeypatch.setattr(torch.cuda, "set_device", lambda d: calls["set_device"].append(torch.device(d)))

    def get_rng_state(device="cuda"):
        return torch.full((4,), torch.device(device).index or 0, dtype=torch.uint8)

    def get_rng_state_all():
        raise AssertionError("a checkpoint holds the training device's state only")

    def set_rng_state(state, device="cuda"):
        assert torch.device(device).index is None or torch.device(device).index < gpus, device
        calls["set_rng_state"].append((state.tolist(), torch.device(device)))
    monkeypatch.setattr(torch.cuda, "get_rng_state", get_rng_state)
    monkeypatch.setattr(torch.cuda, "get_rng_state_all", get_rng_state_all)
    monkeypatch.setattr(torch.cuda, "set_rng_state", set_rng_state)
    return calls


def test_cuda_n_becomes_the_current_device(monkeypatch):
    from btrl.trainer import resolve_device

    calls = _cuda_machine(monkeypatch)
    assert resolve_device("cuda:1") == torch.device("cuda:1")
    assert calls["set_device"] == [torch.device("cuda:1")]
    assert resolve_device("cuda") == torch.device("cuda") and len(calls["set_device"]) == 1  # the current one


def test_cuda_without_a_gpu_is_one_clear_error():
    from btrl.errors import ConfigError
    from btrl.trainer import resolve_device

    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    with pytest.raises(ConfigError, match=r"device=cuda:1, but torch .* sees no CUDA device"):
        resolve_device("cuda:1")


def _checkpointing_trainer(device: str) -> Trainer:
    import numpy as np

    trainer = _trainer()
    trainer.device = torch.device(device)
    trainer.collector = types.SimpleNamespace(rng=np.random.default_rng(0), noise=None)
    trainer.replay.sampling_state, trainer.replay.next_index = np.random.default_rng(0).bit_generator.state, 0
    return trainer


def test_a_two_gpu_checkpoint_resumes_on_one_gpu(monkeypatch):
    calls = _cuda_machine(monkeypatch, gpus=2)
    state = _checkpointing_trainer("cuda:1").state_dict()
    assert state["rng"]["cuda"].tolist() == [1] * 4  # cuda:1's generator, not a list of every GPU's
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    calls = _cuda_machine(monkeypatch, gpus=1)
    _checkpointing_trainer("cuda:0").load_state_dict(state)
    assert calls["set_rng_state"] == [([1] * 4, torch.device("cuda:0"))]
    # A checkpoint of the older format (every GPU's state) gives the training device's entry.
    state["rng"]["cuda"] = [torch.zeros(4, dtype=torch.uint8), torch.ones(4, dtype=torch.uint8)]
    calls["set_rng_state"].clear()
    _checkpointing_trainer("cuda:0").load_state_dict(state)
    assert calls["set_rng_state"] == [([0] * 4, torch.device("cuda:0"))]


def test_cpu_and_gpu_checkpoints_resume_on_the_other(monkeypatch):
    calls = _cuda_machine(monkeypatch)
    state = _checkpointing_trainer("cpu").state_dict()
    assert state["rng"]["cuda"] is None
    _checkpointing_trainer("cuda:0").load_state_dict(state)
    state = _checkpointing_trainer("cuda:0").state_dict()
    _checkpointing_trainer("cpu").load_state_dict(state)  # the CPU's torch RNG is restored, CUDA's ignored
    assert calls["set_rng_state"] == []


@pytest.mark.parametrize("cuda_index, ordinals, expected", [
    (1, None, "1"),            # EGL cannot be asked: the CUDA ordinal itself
    (1, [1, 0, -1], "0"),      # EGL lists the GPUs in another order (and Mesa's software device last)
    (0, [0], "0"),             # a SLURM job that sees its one GPU
    (2, [0, 1, -1], None),     # EGL has no such GPU: left unset, dm_control takes the first that works
])
def test_rendering_follows_the_training_gpu(cuda_index, ordinals, expected, monkeypatch):
    import btrl.envs.dmc

    monkeypatch.setattr(btrl.envs.dmc, "egl_cuda_ordinals", lambda: ordinals)  # what EGL says
    environ = {"MUJOCO_GL": "egl"}
    assert btrl.envs.dmc.render_on_gpu(cuda_index, environ) == expected
    assert environ.get("MUJOCO_EGL_DEVICE_ID") == expected


def test_a_given_egl_device_stands_and_a_cpu_sets_none():
    from btrl.envs.dmc import render_on_gpu

    environ = {"MUJOCO_GL": "egl", "MUJOCO_EGL_DEVICE_ID": "3"}
    assert render_on_gpu(1, environ, [0, 1]) == "3"
    environ = {"MUJOCO_GL": "egl"}
    assert render_on_gpu(None, environ, [0]) is None and "MUJOCO_EGL_DEVICE_ID" not in environ
    environ = {"MUJOCO_GL": "osmesa"}
    assert render_on_gpu(0, environ, [0]) is None and "MUJOCO_EGL_DEVICE_ID" not in environ


def test_btrl_train_sets_the_egl_device_before_dm_control_loads(monkeypatch):
    """precheck runs before validate, whose task check imports dm_control (and so makes the EGL display)."""
    import btrl.envs.dmc
    from btrl import train

    _cuda_machine(monkeypatch)
    order = []
    monkeypatch.delenv("MUJOCO_EGL_DEVICE_ID", raising=False)
    monkeypatch.setattr(btrl.envs.dmc, "egl_cuda_ordinals", lambda: [1, 0])
    monkeypatch.setattr(train, "validate", lambda cfg: order.append(("validate", os.environ.get(
        "MUJOCO_EGL_DEVICE_ID"))))
    train.precheck(["experiment=smoke", "device=cuda:1"])
    assert order == [("validate", "0")]  # EGL's device 0 is CUDA's 1 here


# ------------------------------------------------------------------------------------ compile fallback
class _BrokenBackward(torch.autograd.Function):
    """Identity whose backward raises, as a compiled backward that fails to build does (lazily, at backward)."""

    @staticmethod
    def forward(ctx, x):
        return x.clone()

    @staticmethod
    def backward(ctx, grad):
        raise RuntimeError("inductor: backward lowering failed")


def _compile_with_a_broken_backward(fn, **kwargs):
    def compiled(*args):
        out = fn(*args)
        return tuple(_BrokenBackward.apply(o) for o in out) if isinstance(out, tuple) else _BrokenBackward.apply(out)
    return compiled


def test_a_failing_compiled_backward_falls_back_to_eager(monkeypatch):
    from btrl.world_model.fast import MaybeCompiled

    monkeypatch.setattr(torch, "compile", _compile_with_a_broken_backward)
    weight = torch.nn.Parameter(torch.tensor(2.0))
    step = MaybeCompiled(lambda x: x * weight, enabled=True, name="test step")
    x = torch.ones(3, requires_grad=True)
    with pytest.warns(RuntimeWarning, match=r"test step failed in its backward \(RuntimeError: inductor"):
        y = step(x)
    assert not step.enabled
    y.sum().backward()  # the eager graph: no error in the caller's backward
    assert x.grad.tolist() == [2.0] * 3
    with torch.no_grad():  # without gradients nothing is checked (nor can fail)
        assert MaybeCompiled(lambda x: x + 1, enabled=True)(x).tolist() == [2.0] * 3


@pytest.mark.parametrize("behavior", ["dreamer_v1", "dreamer_v3"])
def test_an_update_with_broken_compiled_backwards_trains_eagerly(monkeypatch, behavior):
    """agent.compile=true where the compiled backward fails (the fallback covered the forward only): the update
    warns once per step function and its gradients are the eager ones."""
    monkeypatch.setattr(torch, "compile", _compile_with_a_broken_backward)
    trainer = _trainer(behavior)
    trainer.agent.compile_steps()
    with pytest.warns(RuntimeWarning, match="failed in its backward") as caught:
        trainer.update()
    # DreamerV3's REINFORCE actor imagines without gradients: its compiled step has no backward to fail.
    backprop = behavior == "dreamer_v1"
    assert {str(w.message).split(" failed")[0] for w in caught} == {
        "btrl: torch.compile of RSSM filter step", *(["btrl: torch.compile of imagination step"] * backprop)}
    assert not trainer.agent.world_model.rssm._filter.enabled
    assert trainer.agent.behavior._step.enabled is not backprop
    assert trainer.skipped_updates == 0


# ------------------------------------------------------------------------------------ the meta device
OBJECTIVES = ("dreamer", "cvrl", "btrl", "btrl_r2", "tpc", "none")


@pytest.mark.parametrize("behavior", ["dreamer_v1", "dreamer_v3"])
@pytest.mark.parametrize("objective", OBJECTIVES)
def test_every_objective_and_behaviour_runs_on_the_meta_device(objective, behavior):
    """An update and an action on tensors of device 'meta' (shapes only, no data): a tensor made on the CPU
    where the batch's device was meant (`torch.zeros(n)` without device=), or a host read (`.item()`, `bool()`),
    fails here as it would be a device mismatch or a sync on a GPU."""
    from btrl.config_checks import check_overrides
    from btrl.restore import build_agent

    cfg = check_overrides(["experiment=smoke", f"objective={objective}", f"behavior={behavior}"])
    agent = build_agent(cfg, action_dim=2).to("meta")
    size, (B, T) = cfg.env.size, (cfg.trainer.batch_size, cfg.trainer.batch_length)
    meta = torch.device("meta")
    batch = {"obs": torch.empty(B, T, size, size, 3, dtype=torch.uint8, device=meta),
             "action": torch.empty(B, T, 2, device=meta), "reward": torch.empty(B, T, device=meta),
             "is_first": torch.empty(B, T, dtype=torch.bool, device=meta)}
    # A non-logging update (diagnostics=True copies images to the host, at log steps only).
    losses, metrics = agent.training_step(batch)
    assert set(losses) == {"model", "actor", "critic"}
    assert all(v.device == meta for v in (*losses.values(), *metrics.values())), objective
    torch.stack([loss.float() for loss in losses.values()]).sum().backward()
    assert all(p.grad is None or p.grad.device == meta for p in agent.parameters())
    losses, _ = agent.behavior_step()
    torch.stack([loss.float() for loss in losses.values()]).sum().backward()
    state = agent.initial_state(3, meta)
    for explore in (True, False):
        action, state = agent.act(torch.empty(3, size, size, 3, dtype=torch.uint8, device=meta), state, explore)
        assert action.shape == (3, 2) and action.device == meta


# ------------------------------------------------------------------------------------ the GPU's λ-return
def test_the_unrolled_lambda_return_equals_its_explicit_recursion():
    """The whole-horizon form a GPU runs (lambda_return on any device but a CPU), against the recursion."""
    import numpy as np

    from btrl.behavior import lambda_return
    from test_behavior import explicit_lambda_return

    rng = np.random.default_rng(0)
    reward, value = rng.normal(size=(7, 3)), rng.normal(size=(7, 3))
    discount = rng.uniform(0.5, 1.0, size=(7, 3))
    discount[2, 1] = 0.0  # a terminal step: a zero product, exact without division
    bootstrap = rng.normal(size=3)
    for lam in (0.0, 0.5, 0.95, 1.0):
        got = lambda_return(*(torch.tensor(x) for x in (reward, value, discount, bootstrap)), lam, unrolled=True)
        np.testing.assert_allclose(got.numpy(), explicit_lambda_return(reward, value, discount, bootstrap, lam),
                                   rtol=1e-12, atol=1e-14)
    # Gradients too, in float32 as the behaviours call it.
    r, v = (torch.tensor(x, dtype=torch.float32, requires_grad=True) for x in (reward, value))
    d, b = torch.tensor(discount, dtype=torch.float32), torch.tensor(bootstrap, dtype=torch.float32)
    grads = [torch.autograd.grad(lambda_return(r, v, d, b, 0.95, unrolled=u).sum(), (r, v)) for u in (False, True)]
    for loop, unrolled in zip(*grads):
        torch.testing.assert_close(unrolled, loop)


def test_the_slow_critic_ema_moves_every_parameter_by_its_rate():
    from btrl.behavior.dreamer_v3 import DreamerV3Behavior

    behavior = _tiny_agent(DreamerV3Behavior).behavior
    with torch.no_grad():
        for p in behavior.critic.parameters():
            p.add_(1.0)
    before = [p.clone() for p in behavior.slow_critic.parameters()]
    behavior._update_slow_critic()
    for old, slow, fast in zip(before, behavior.slow_critic.parameters(), behavior.critic.parameters()):
        torch.testing.assert_close(slow, old + behavior.slow_critic_rate * (fast - old))
        assert not slow.requires_grad
