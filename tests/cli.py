"""Run the real `btrl-train` entry point in a subprocess (shared by the end-to-end tests)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def cli_env() -> dict:
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), BTRL_NO_PROGRESS="1",
               OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    env.pop("HYDRA_FULL_ERROR", None)
    return env


def train(*overrides: str, cwd: Path = ROOT, timeout: float = 300, check: bool = True,
          env: dict | None = None) -> subprocess.CompletedProcess:
    """`python -m btrl.train <overrides>`; raises with the output when it fails and `check`."""
    proc = subprocess.run([sys.executable, "-m", "btrl.train", *overrides], cwd=cwd, env=env or cli_env(),
                          capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"btrl-train failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}")
    return proc


def read_metrics(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]
