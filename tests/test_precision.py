"""trainer.precision: names, `auto` (bf16 only where the hardware computes in it), the warning for emulated bf16."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from btrl.errors import ConfigError
from btrl.precision import check_precision, cpu_flags, native_bf16, resolve_precision

CPU = torch.device("cpu")
AVX2 = frozenset({"fpu", "sse2", "avx2", "fma"})  # an AMD EPYC of this project's machines
AMX = frozenset({"avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile"})  # a Sapphire Rapids Xeon
ZEN4 = frozenset({"avx2", "avx512f", "avx512_bf16"})


def test_names_and_the_number_hydra_makes_of_32():
    assert [check_precision(p) for p in ("32", 32, "bf16", "auto")] == ["32", "32", "bf16", "auto"]
    for bad in ("16", 16, "fp16", True, None, 32.0):
        with pytest.raises(ConfigError, match="trainer.precision must be '32', 'bf16' or 'auto'"):
            check_precision(bad)


def test_native_bf16_on_a_cpu_follows_its_flags():
    assert not native_bf16(CPU, AVX2)
    assert native_bf16(CPU, AMX) and native_bf16(CPU, ZEN4)


def test_auto_picks_bf16_only_where_it_is_native():
    assert resolve_precision("auto", CPU, AMX) == "bf16"
    assert resolve_precision("auto", CPU, ZEN4) == "bf16"
    assert resolve_precision("auto", CPU, AVX2) == "32"
    assert resolve_precision(32, CPU, AMX) == "32"  # an explicit choice stands


def test_explicit_bf16_without_native_support_warns_but_runs_bf16():
    with pytest.warns(RuntimeWarning, match="without AMX or AVX512-BF16.*trainer.precision=auto"):
        assert resolve_precision("bf16", CPU, AVX2) == "bf16"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert resolve_precision("bf16", CPU, AMX) == "bf16"
        assert resolve_precision("32", CPU, AVX2) == "32"


def test_cpu_flags_are_read_from_cpuinfo(tmp_path: Path):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: fpu sse2 avx2 fma\n\n"
                       "processor\t: 1\nflags\t\t: fpu sse2 avx2 fma\n")
    assert cpu_flags.__wrapped__(cpuinfo) == {"fpu", "sse2", "avx2", "fma"}
    assert cpu_flags.__wrapped__(tmp_path / "missing") == frozenset()


def test_without_cpuinfo_onednn_answers_and_a_missing_op_means_no(monkeypatch):
    monkeypatch.setattr(torch.backends.mkldnn, "is_available", lambda: True)
    monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda: True, raising=False)
    assert native_bf16(CPU, frozenset())

    def missing():
        raise RuntimeError("no such op")
    monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", missing, raising=False)
    assert not native_bf16(CPU, frozenset())
    assert resolve_precision("auto", CPU, frozenset()) == "32"


def test_experiment_cpu_builds_a_trainer_with_this_machines_precision():
    conf = Path(__file__).resolve().parents[1] / "conf"
    with initialize_config_dir(config_dir=str(conf), version_base="1.3", job_name="test_precision"):
        cfg = compose(config_name="config", overrides=["experiment=cpu"])
        assert cfg.trainer.precision == "auto"
        trainer = instantiate(cfg.trainer, device="cpu", callbacks=[])
        assert trainer.precision == ("bf16" if native_bf16(CPU) else "32")
        # `trainer.precision=32` on the command line reaches the Trainer as the number 32.
        cfg = compose(config_name="config", overrides=["trainer.precision=32"])
        assert instantiate(cfg.trainer, device="cpu", callbacks=[]).precision == "32"


@pytest.mark.parametrize("capability, chosen", [((7, 0), "32"), ((7, 5), "32"), ((8, 0), "bf16"), ((9, 0), "bf16")])
def test_auto_on_cuda_follows_the_gpus_capability(monkeypatch, capability, chosen):
    """A V100 (7.0) or T4 (7.5) emulates bf16: float32; Ampere (8.0) and Hopper (9.0) compute in it: bf16."""
    from btrl.trainer import Trainer

    asked = []
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: asked.append(device) or capability)
    assert resolve_precision("auto", torch.device("cuda:1")) == chosen
    assert asked == [torch.device("cuda:1")]  # the training device's, not the current one's
    # Through the Trainer, as `device=cuda trainer.precision=auto` builds it.
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    saved = torch.get_float32_matmul_precision(), torch.backends.cudnn.benchmark, torch.backends.cudnn.allow_tf32
    try:
        assert Trainer(device="cuda", precision="auto").precision == chosen
    finally:
        torch.set_float32_matmul_precision(saved[0])
        torch.backends.cudnn.benchmark, torch.backends.cudnn.allow_tf32 = saved[1:]
    if chosen == "32":
        with pytest.warns(RuntimeWarning, match=r"trainer.precision=bf16 on cuda.*no native bf16"):
            assert resolve_precision("bf16", torch.device("cuda")) == "bf16"


def test_cpu_model_and_flags_from_one_cpuinfo(tmp_path):
    from btrl.precision import cpu_flags, cpu_model

    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: AMD EPYC 7B13\nflags\t\t: fpu avx2 fma\n")
    assert cpu_model(info) == "AMD EPYC 7B13" and cpu_flags(info) == {"fpu", "avx2", "fma"}
    assert cpu_model(tmp_path / "missing") == "unknown CPU" and cpu_flags(tmp_path / "missing") == frozenset()
