"""`make bench`'s experiment=cpu rows: the update at experiment=cpu sizes and the split of a real run."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_all  # noqa: E402


@pytest.mark.slow
def test_cpu_update_and_run_rows_quick(monkeypatch):
    monkeypatch.setenv("BTRL_NO_PROGRESS", "1")
    args = bench_all.parse_args(["--quick", "--parts", "cpu_update", "run_cpu", "--cpu-threads", "1",
                                 "--cpu-variants", "plain", "btrl:bf16", "--no-save"])
    # The sizes come from conf/experiment/cpu.yaml (the quick run shrinks the model and batch only).
    cpu = bench_all.cpu_update_args(bench_all.parse_args([]), threads=1)
    assert (cpu.size, cpu.batch, cpu.length, cpu.action_dim) == ("small", 16, 32, 1)
    assert cpu.behavior["actor_units"] == 128 and cpu.behavior["critic_layers"] == 2
    # --emulated: the bf16 row also where this CPU emulates bf16 (tiny sizes, so seconds).
    rows = {r["name"]: r for r in bench_all.main(["--quick", "--parts", "cpu_update", "run_cpu", "--cpu-threads",
                                                  "1", "--cpu-variants", "plain", "btrl:bf16", "--no-save",
                                                  "--emulated"])}
    assert args.cpu_variants == ["plain", "btrl:bf16"]
    fast, plain = rows["update/cpu/btrl/bf16/1t"], rows["update/cpu/plain/1t"]
    assert fast["baseline"] == "update/cpu/plain/1t" and fast["threads"] == 1
    assert fast["ratio"] == pytest.approx(fast["median"] / plain["median"])
    phases = {name.split("/")[-1]: r["median"] for name, r in rows.items() if name.startswith("run/")}
    assert set(phases) == {"collect", "update", "log", "evaluate", "other", "wall"}
    assert phases["update"] > 0 and phases["collect"] > 0 and phases["evaluate"] > 0
    assert phases["other"] >= 0
    assert sum(v for k, v in phases.items() if k != "wall") == pytest.approx(phases["wall"])


@pytest.mark.slow
def test_benchmarks_import_the_code_of_their_own_checkout(tmp_path):
    """A decoy btrl on PYTHONPATH (another checkout) loses to this checkout's src, in bench_repr's spawned
    workers too: a long benchmark started from a frozen worktree measures that worktree's code."""
    import subprocess

    from cli import cli_env

    root = Path(__file__).resolve().parents[1]
    decoy = tmp_path / "other" / "btrl"
    decoy.mkdir(parents=True)
    (decoy / "__init__.py").write_text("")
    script = ("import multiprocessing as mp, sys; sys.path.insert(0, sys.argv[1]); import bench_repr, btrl; "
              "print(btrl.__file__); "
              "print(mp.get_context('spawn').Pool(1).apply(eval, (\"__import__('btrl').__file__\",)))")
    proc = subprocess.run([sys.executable, "-c", script, str(root / "benchmarks")], cwd=tmp_path, text=True,
                          capture_output=True, check=True, env=dict(cli_env(), PYTHONPATH=str(decoy.parent)))
    here = str(root / "src" / "btrl" / "__init__.py")
    assert proc.stdout.split() == [here, here]


@pytest.mark.parametrize("native", [False, True])
def test_bf16_rows_are_skipped_with_their_reason_where_bf16_is_emulated(monkeypatch, capsys, native):
    """An AVX2 CPU emulates bf16 (107-153 s per full-size update): `make bench` skips those rows, saying why."""
    monkeypatch.setattr(bench_all, "native_bf16", lambda device: native)
    args = bench_all.parse_args(["--quick", "--parts", "update", "--variants", "plain", "btrl", "btrl:bf16",
                                 "--repeats", "1", "--no-save"])
    rows = bench_all.update_rows(args)
    skipped = [line for line in capsys.readouterr().out.splitlines() if line.startswith("skipped")]
    names = [r["name"] for r in rows]
    if native:
        assert names == ["update/plain", "update/btrl", "update/btrl/bf16"] and not skipped
    else:
        assert names == ["update/plain", "update/btrl"]
        assert skipped == ["skipped btrl:bf16: cpu has no native bf16 (btrl.precision.native_bf16), so it would "
                           "time emulated bf16; --emulated runs it anyway"]
    # --emulated times them anyway; the experiment=cpu rows go through the same filter.
    assert bench_all.native_variants(["plain", "btrl:bf16"], "cpu", emulated=True) == ["plain", "btrl:bf16"]
    cpu = bench_all.native_variants(list(bench_all.CPU_VARIANTS), "cpu")
    assert cpu == (list(bench_all.CPU_VARIANTS) if native else ["plain", "dreamer", "btrl"])
