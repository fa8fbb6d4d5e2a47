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


def test_cpu_models_time_the_v3_world_model_as_a_ratio_to_the_v1_model(monkeypatch):
    """`--cpu-models dreamer_v3_cpu` times each variant with the v3 world model too, round-robin, each row a ratio
    to the preset's own model (model=small) in the same variant and threads, with this machine's name."""
    from btrl.precision import cpu_model

    monkeypatch.setenv("BTRL_NO_PROGRESS", "1")
    flags = ["--parts", "cpu_update", "--cpu-experiment", "cpu_best", "--cpu-models", "dreamer_v3_cpu",
             "--cpu-variants", "dreamer", "--cpu-threads", "1"]
    # The sizes and the behaviour are experiment=cpu_best's (the quick run shrinks the models and the batch only).
    full = bench_all.cpu_update_args(bench_all.parse_args(flags), threads=1)
    assert (full.models, full.batch, full.length, full.behavior_name) == (["small", "dreamer_v3_cpu"], 8, 32,
                                                                           "dreamer_v3")
    rows = {r["name"]: r for r in bench_all.main(["--quick", *flags, "--repeats", "2", "--no-save"])}
    v1, v3 = rows["update/cpu_best/dreamer/1t"], rows["update/cpu_best/dreamer/dreamer_v3_cpu/1t"]
    assert set(rows) == {v1["name"], v3["name"]}
    assert v1["baseline"] is None and v3["baseline"] == v1["name"]
    assert v3["ratio"] == pytest.approx(v3["median"] / v1["median"])
    assert v3["ratio_paired_min"] <= v3["ratio_paired"] <= v3["ratio_paired_max"] and v3["n"] == 2
    assert (v1["size"], v3["size"]) == ("tiny", "dreamer_v3_tiny")
    for r in (v1, v3):
        assert (r["machine"], r["experiment"], r["behavior"], r["objective"], r["precision"], r["threads"]) == (
            cpu_model(), "cpu_best", "dreamer_v3", "dreamer", "32", 1)


def test_saved_rows_of_two_machines_are_both_kept(tmp_path, monkeypatch):
    """speed.json merges by (name, machine): a rerun replaces its own machine's row, another machine's stays."""
    import json

    from _common import save_rows

    import btrl.precision
    from btrl.analysis.report import Results, render_table

    monkeypatch.setattr(btrl.precision, "cpu_model", lambda: "Test CPU")  # this machine, for rows without one
    path = tmp_path / "speed.json"

    def timing(median: float, machine: str | None = None) -> dict:
        r = bench_all.row("update/cpu_best/dreamer/1t", [median], "s/update")
        return r if machine is None else {**r, "machine": machine}

    save_rows([timing(1.0, "AMX Xeon"), timing(2.0, "AMD EPYC")], path)
    save_rows([timing(3.0, "AMD EPYC"), timing(4.0)], path)
    saved = [(r["machine"], r["median"]) for r in json.loads(path.read_text())["rows"]]
    assert saved == [("AMX Xeon", 1.0), ("AMD EPYC", 3.0), ("Test CPU", 4.0)]
    # A table shows one machine's rows; rows of one name from two machines without machine= are an error.
    table = render_table(Results(tmp_path), "speed", "prefix=update/ machine=AMX_Xeon")
    assert "| update/cpu_best/dreamer/1t | 1.000 |" in table and table.count("update/cpu_best") == 1
    with pytest.raises(ValueError, match="give the table machine="):
        render_table(Results(tmp_path), "speed", "prefix=update/")
