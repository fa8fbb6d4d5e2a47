"""Suite-wide hooks."""

from __future__ import annotations

import pytest

# The files that take longest, longest first (the whole suite with --durations=0). `make test`'s workers
# (pytest-xdist, --dist loadfile) take files in collection order, each worker the next one as it runs dry, so a long
# file collected last would run alone at the end while the other worker idles; longest first, they end together.
# Files not named keep their alphabetical order after these.
SLOWEST_FILES = ("test_probe_cli.py", "test_train_cli.py", "test_reliability.py", "test_repr_curves.py",
                 "test_evaluate.py", "test_report.py", "test_analysis.py", "test_notebooks.py", "test_multirun.py",
                 "test_configs.py", "test_short_runs.py", "test_dreamer_v3_model.py", "test_learn_check.py",
                 "test_bench.py", "test_bad_input.py", "test_gpu_path.py", "test_optimizer_options.py",
                 "test_objective_options.py", "test_behavior_v3.py", "test_reward_probe.py", "test_wandb.py")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    rank = {name: i for i, name in enumerate(SLOWEST_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: each file's own order is kept
