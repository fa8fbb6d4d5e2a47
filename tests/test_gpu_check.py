"""`make gpu-check DRY=1`: the GPU owner's check runs end to end on a CPU at tiny sizes and saves what it promises."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import gpu_check  # noqa: E402

pytestmark = pytest.mark.slow


def test_dry_gpu_check_reports_the_machine_updates_syncs_env_and_a_projected_run(tmp_path, monkeypatch):
    monkeypatch.setenv("BTRL_NO_PROGRESS", "1")
    # Fewer steps than DRY=1's: two objectives, eager variants (compiling is a minute on a CPU), a short run.
    data = gpu_check.main(["--dry", "--objectives", "dreamer", "btrl_r2", "--variants", "fp32", "bf16",
                           "--updates", "1", "--repeats", "1", "--env-steps", "5", "--run-steps", "300",
                           "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "gpu_check.json").read_text())
    assert saved["dry"] is True and saved["rows"] == json.loads(json.dumps(data["rows"]))
    info = saved["machine"]
    assert info["device"] == "cpu" and info["gpu"] is None and info["torch"]
    assert {"driver", "gl_renderer", "cuda", "native_bf16"} <= set(info)
    assert info["gl_renderer"] and not info["gl_renderer"].startswith("unknown")
    rows = {r["name"]: r for r in saved["rows"]}
    updates = [f"update/{o}/{v}" for o in ("dreamer", "btrl_r2") for v in ("fp32", "bf16")]
    updates += ["update/dreamer_v3/bf16", "update/r2dreamer/bf16"]  # the DreamerV3 presets, on the tiny v3 model
    assert [n for n in rows if n.startswith("update/")] == updates
    for name in updates:
        assert rows[name]["updates_per_s"] > 0 and rows[name]["host_syncs_per_update"] == 0, name
        assert rows[name]["skipped"] == 0 and rows[name]["compile_fallbacks"] == []
    assert rows["update/dreamer/bf16"]["precision"] == "bf16"
    assert rows["env/cheetah_run/clean"]["median"] > 0 and rows["env/cheetah_run"]["median"] > 0  # natural
    run = saved["run"]
    assert run["env_steps"] == 300 and run["updates"] > 0
    assert set(run["phases_s"]) == {"collect", "update", "log", "evaluate", "other"}
    assert sum(run["phases_s"].values()) == pytest.approx(run["wall_s"])
    projection = run["projection"]
    assert projection["env_steps"] == 1_000_000 and projection["hours"] > 0
    assert projection["hours"] == pytest.approx(sum(projection["phases_s"].values()) / 3600)


def test_dry_defaults_stay_small_and_leave_results_alone():
    args = gpu_check.parse_args(["--dry"])
    assert args.device == "cpu" and "experiment=smoke" in args.base and args.out is None
    assert args.compile_objectives == ["dreamer"]  # one compile: a minute on a CPU
    full = gpu_check.parse_args([])
    assert full.device == "cuda" and full.objectives == ["dreamer", "cvrl", "btrl", "btrl_r2"]
    assert full.variants == ["fp32", "bf16", "compile"] and full.run_steps == 20_000
    assert full.presets == ["dreamer_v3", "r2dreamer"]
    assert "experiment=smoke" not in full.base + full.run_base and "background=builtin" in full.run_base
