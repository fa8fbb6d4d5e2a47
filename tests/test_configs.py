"""Every config composes, and every experiment's sweep expands to the jobs its figure needs.

In-process with `hydra.compose`; sweeps are expanded by Hydra's own BasicSweeper code (the params of the
composed config, then the command line, exactly as `btrl-train -m` does), without launching anything.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra._internal.core_plugins import basic_sweeper
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.utils import instantiate
from omegaconf import OmegaConf

import btrl.train  # noqa: F401  (registers the btrl_run_dir / btrl_output_subdir resolvers)
from btrl.config_checks import validate
from btrl.envs import TASKS, resolve_task
from btrl.errors import ConfigError

CONF = Path(__file__).resolve().parents[1] / "conf"
GROUPS = ["task", "background", "objective", "model", "behavior", "trainer", "callbacks", "env"]
EXPERIMENTS = sorted(p.stem for p in (CONF / "experiment").glob("*.yaml"))
FIGURE_EXPERIMENTS = ["paper_main", "ablate_proj_dim", "ablate_bt_weight", "ablate_bt_lambda"]
SEEDS = ("0", "1", "2")


def options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


@pytest.fixture(scope="module", autouse=True)
def hydra_conf():
    # One initialisation for the module: composing is then cheap.
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3", job_name="test_configs"):
        yield


def compose_cfg(*overrides: str, hydra: bool = False):
    """The config `btrl-train <overrides>` would run with (`hydra=True`: with the `hydra` node)."""
    return compose(config_name="config", overrides=list(overrides), return_hydra_config=hydra)


def sweep_jobs(*args: str) -> list[list[str]]:
    """The jobs of `btrl-train -m <args>`: one list of overrides per job, as the basic sweeper makes them."""
    parser = OverridesParser.create()
    # As in a multirun, the config that holds the sweeper's params is composed without the sweep overrides.
    fixed = [o.input_line for o in parser.parse_overrides(list(args)) if not o.is_sweep_override()]
    params = OmegaConf.to_container(compose_cfg(*fixed, hydra=True).hydra.sweeper.params) or {}
    # Looked up now: Hydra's plugin discovery re-imports its core plugin modules.
    sweeper = basic_sweeper.BasicSweeper(max_batch_size=None, params=params)
    overrides = parser.parse_overrides(sweeper._parse_config() + list(args))
    (batch,) = sweeper.split_arguments(overrides, max_batch_size=None)
    return batch


def job_values(job: list[str]) -> dict[str, str]:
    return dict(item.split("=", 1) for item in job)


# ------------------------------------------------------------------------------------------- composing
def test_there_are_the_report_experiments():
    assert set(FIGURE_EXPERIMENTS) | {"smoke", "cpu"} <= set(EXPERIMENTS)


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_experiment_composes_and_validates(experiment):
    cfg = compose_cfg(f"experiment={experiment}")
    OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
    validate(cfg)
    for part in ("model", "objective", "behavior", "agent"):  # every _target_ imports
        assert callable(instantiate(cfg[part]))


# Experiments that choose their behaviour learner (and set its options); every other one leaves Dreamer v1's.
BEHAVIOR_EXPERIMENTS = {e: "btrl.behavior.DreamerV3Behavior" for e in ("cpu_best", "cpu_dreamer_v3", "dreamer_v3",
                                                                     "r2dreamer")}


@pytest.mark.parametrize("experiment", [e for e in EXPERIMENTS if e not in BEHAVIOR_EXPERIMENTS])
def test_experiment_composes_with_every_behavior(experiment):
    for behavior in options("behavior"):
        cfg = compose_cfg(f"experiment={experiment}", f"behavior={behavior}")
        validate(cfg)
        # The experiment's sizes reach every behaviour, and each builds with them.
        assert cfg.behavior.actor_units == compose_cfg(f"experiment={experiment}").behavior.actor_units
        assert isinstance(instantiate(cfg.behavior)(feat_dim=8, action_dim=2), torch.nn.Module)
    # Dreamer v1 stays the default.
    assert compose_cfg(f"experiment={experiment}").behavior._target_ == "btrl.behavior.ActorCritic"


def test_cpu_best_is_the_learn_check_row_it_stands_for():
    """experiment=cpu_best is the measured row: the pink-noise row of results/learn_check.json (experiment=cpu +
    its overrides) with twice the updates on half the batch, and the objective its runs trained (Dreamer)."""
    from btrl.analysis import results

    cfg = compose_cfg("experiment=cpu_best")
    assert cfg.behavior._target_ == BEHAVIOR_EXPERIMENTS["cpu_best"]
    assert cfg.objective._target_.endswith("ReconstructionObjective")  # not the default BTRL
    validate(cfg)
    data = results.load("learn_check")
    pink = data["rows"]["v3_pink_kl_clean"]
    assert {r["objective"] for r in data["runs"] if r["row"] == "v3_best_clean"} == {"dreamer"}
    by_hand = compose_cfg(f"experiment={pink['experiment']}", "behavior=dreamer_v3", "objective=dreamer",
                          *pink["extra"], "trainer.train_ratio=0.1", "trainer.batch_size=8")
    assert OmegaConf.to_container(cfg) == OmegaConf.to_container(by_hand)
    assert data["rows"]["v3_best_clean"]["experiment"] == "cpu_best"  # so --reproduce trains the preset
    # Its behaviour settings do not fit Dreamer v1's learner: one line, before anything is built.
    with pytest.raises(ConfigError, match=r"behavior\.actor_mean_reg is not a setting of btrl\.behavior\.ActorCritic"):
        validate(compose_cfg("experiment=cpu_best", "behavior=dreamer_v1"))
    # The same frames replayed per env step as experiment=cpu: twice the updates on half the batch.
    cpu = compose_cfg("experiment=cpu").trainer
    assert cfg.trainer.train_ratio * cfg.trainer.batch_size == cpu.train_ratio * cpu.batch_size
    assert cfg.trainer.batch_length == cpu.batch_length


def test_a_setting_its_target_does_not_take_is_refused_for_any_part():
    cfg = compose_cfg("experiment=smoke")
    OmegaConf.set_struct(cfg, False)
    cfg.model.actor_mean_reg = 0.1
    with pytest.raises(ConfigError, match=r"model\.actor_mean_reg is not a setting of btrl\.world_model\.WorldModel"):
        validate(cfg)


@pytest.mark.parametrize("experiment", FIGURE_EXPERIMENTS)
def test_figure_experiments_are_full_scale_on_natural_backgrounds(experiment):
    cfg = compose_cfg(f"experiment={experiment}")
    assert cfg.trainer.steps == 500_000
    assert cfg.background.source == "builtin" and cfg.background.mask == "segmentation"
    assert cfg.model.deter == 200  # Dreamer v1 sizes, not the smoke/cpu ones
    if experiment.startswith("ablate_"):
        assert cfg.objective._target_.endswith("BarlowTwinsObjective") and cfg.task.name == "cheetah_run"


@pytest.mark.parametrize("group,option", [(g, o) for g in GROUPS for o in options(g)])
def test_every_group_option_composes(group, option, tmp_path):
    extra = [f"background.source={tmp_path}"] if (group, option) == ("background", "path") else []
    cfg = compose_cfg(f"{group}={option}", *extra)
    OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
    if extra:  # an empty folder composes but is refused before any environment starts
        with pytest.raises(ConfigError, match="no frame folders"):
            validate(cfg)
    else:
        validate(cfg)
    if group == "task":
        assert cfg.task.name == option and resolve_task(cfg.task.name)
    if group in ("objective", "model", "behavior"):
        assert callable(instantiate(cfg[group]))
    if group == "trainer":
        assert callable(instantiate(cfg.trainer, _partial_=True))


def test_tasks_are_the_reports_six():
    assert set(options("task")) == set(TASKS) and len(TASKS) == 6


@pytest.mark.parametrize("experiment", FIGURE_EXPERIMENTS)
@pytest.mark.parametrize("scale", ["smoke", "cpu"])
def test_a_figure_experiment_at_small_scale_by_selecting_two_experiments(experiment, scale):
    cfg = compose_cfg(f"experiment=[{experiment},{scale}]")
    small = compose_cfg(f"experiment={scale}")
    assert cfg.trainer == small.trainer and cfg.model == small.model and cfg.env == small.env
    assert cfg.callbacks == small.callbacks and cfg.behavior == small.behavior
    assert cfg.background == compose_cfg(f"experiment={experiment}").background  # the figure's own parts
    validate(cfg)
    # Still the figure's sweep.
    assert len(sweep_jobs(f"experiment=[{experiment},{scale}]")) == len(sweep_jobs(f"experiment={experiment}"))


# ---------------------------------------------------------------------------------------------- sweeps
EXPECTED_SWEEPS = {
    "paper_main": {"objective": ("dreamer", "cvrl", "btrl"), "task": tuple(TASKS), "seed": SEEDS},
    "ablate_proj_dim": {"objective.proj_dim": ("200", "1000"), "seed": SEEDS},
    "ablate_bt_weight": {"objective.weight": ("0.0001", "0.001", "0.01", "0.1", "1", "10"), "seed": SEEDS},
    "ablate_bt_lambda": {"objective.lambd": ("0.001", "0.01", "0.1", "1"), "seed": SEEDS},
}


def _normalise(key: str, value: str) -> str:
    # 1e-4 and 0.0001 are the same sweep value; compare numbers as numbers.
    try:
        number = float(value)
    except ValueError:
        return value
    return f"{number:g}" if key != "seed" else value


@pytest.mark.parametrize("experiment", FIGURE_EXPERIMENTS)
def test_sweep_expands_to_the_figures_jobs(experiment):
    expected = EXPECTED_SWEEPS[experiment]
    jobs = sweep_jobs(f"experiment={experiment}")
    assert len(jobs) == math.prod(len(v) for v in expected.values())  # 54, 6, 18, 12
    values = [job_values(job) for job in jobs]
    assert len({tuple(sorted(v.items())) for v in values}) == len(jobs)  # no job twice
    for key, wanted in expected.items():
        got = {_normalise(key, v[key]) for v in values}
        assert got == {_normalise(key, w) for w in wanted}, key
    assert all(v["experiment"] == experiment for v in values)


@pytest.mark.parametrize("experiment", [e for e in FIGURE_EXPERIMENTS if e != "paper_main"])
def test_every_ablation_job_composes_with_its_value(experiment):
    (key,) = [k for k in EXPECTED_SWEEPS[experiment] if k != "seed"]
    for job in sweep_jobs(f"experiment={experiment}", "seed=1"):  # one seed: the values are what matter
        cfg = compose_cfg(*job)
        validate(cfg)
        assert float(OmegaConf.select(cfg, key)) == float(job_values(job)[key])
        assert cfg.seed == 1


def test_paper_main_jobs_compose_to_their_objective_and_task():
    jobs = sweep_jobs("experiment=paper_main", "seed=0")
    assert len(jobs) == 18
    targets = {"dreamer": "ReconstructionObjective", "cvrl": "InfoNCEObjective", "btrl": "BarlowTwinsObjective"}
    for job in jobs:
        values = job_values(job)
        cfg = compose_cfg(*job)
        assert cfg.objective._target_.endswith(targets[values["objective"]])
        assert cfg.task.name == values["task"] and cfg.seed == 0 and cfg.trainer.steps == 500_000


def test_no_sweep_crosses_objectives_with_an_objective_only_key():
    for experiment in EXPERIMENTS:
        params = compose_cfg(f"experiment={experiment}", hydra=True).hydra.sweeper.params or {}
        keys = set(params)
        assert not ("objective" in keys and any(k.startswith("objective.") for k in keys)), experiment


@pytest.mark.parametrize("args,count", [
    (("seed=0",), 18),
    (("seed=0", "task=cartpole_swingup"), 3),
    (("seed=0", "task=cartpole_swingup", "objective=btrl,dreamer"), 2),
    (("seed=0,1", "task=cheetah_run,walker_run", "objective=cvrl"), 4),
])
def test_command_line_sweep_keys_replace_the_experiments(args, count):
    jobs = sweep_jobs("experiment=paper_main", *args, "trainer.steps=400", "model=tiny")
    assert len(jobs) == count
    given = {a.split("=")[0]: set(a.split("=")[1].split(",")) for a in args}
    for job in jobs:
        values = job_values(job)
        assert values["trainer.steps"] == "400" and values["model"] == "tiny"
        for key, allowed in given.items():
            assert values[key] in allowed
    cfg = compose_cfg(*jobs[0])
    assert cfg.trainer.steps == 400 and cfg.model.deter == compose_cfg("model=tiny").model.deter


def test_an_ablation_shrinks_the_same_way():
    jobs = sweep_jobs("experiment=ablate_bt_weight", "seed=0", "objective.weight=1e-3,1")
    assert sorted(float(job_values(j)["objective.weight"]) for j in jobs) == [0.001, 1.0]


# -------------------------------------------------------------------------------------------- launchers
def _launcher(name: str, *overrides: str) -> dict:
    cfg = compose_cfg(f"hydra/launcher={name}", *overrides, hydra=True)
    return OmegaConf.to_container(cfg.hydra.launcher, resolve=True)


def test_joblib_launcher_uses_every_core_by_default():
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    launcher = _launcher("joblib")
    assert launcher["_target_"].endswith("JoblibLauncher")
    # -1: as many jobs as cores; loky then gives each worker OMP_NUM_THREADS = cores // n_jobs.
    assert launcher["n_jobs"] == -1 and launcher["prefer"] == "processes"


def test_btrl_local_launcher_is_submitit_with_one_thread_per_job():
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    launcher = _launcher("btrl_local")
    assert launcher["_target_"].endswith("submitit_launcher.LocalLauncher")
    assert launcher["cpus_per_task"] == 1 and launcher["gpus_per_node"] == 0
    assert "export OMP_NUM_THREADS=1" in launcher["setup"]


def test_btrl_slurm_launcher_renders_the_sbatch_script(tmp_path, monkeypatch):
    """The plugin's own launch() maps our config to submitit; the sbatch text holds what we asked for."""
    submitit = pytest.importorskip("submitit")
    from hydra_plugins.hydra_submitit_launcher.submitit_launcher import SlurmLauncher

    fake_bin = tmp_path / "bin"
    fake_bin.mkdir()
    (fake_bin / "srun").write_text("#!/bin/sh\n")  # submitit only checks that SLURM is installed
    (fake_bin / "srun").chmod(0o755)
    monkeypatch.setenv("PATH", f"{fake_bin}:{__import__('os').environ['PATH']}")
    cfg = compose_cfg("hydra/launcher=btrl_slurm", "hydra.launcher.partition=gpu", "hydra.launcher.cpus_per_task=6",
                      f"hydra.sweep.dir={tmp_path / 'sweep'}", hydra=True)
    launcher = instantiate(cfg.hydra.launcher)
    assert isinstance(launcher, SlurmLauncher)
    launcher.config, launcher.task_function, launcher.hydra_context = cfg, print, object()

    captured = {}

    class Submitted(Exception):
        pass

    def map_array(executor, *args):
        captured["executor"] = executor
        raise Submitted

    monkeypatch.setattr(submitit.AutoExecutor, "map_array", map_array)
    with pytest.raises(Submitted):
        launcher.launch([["experiment=paper_main", "seed=0"]], initial_job_idx=0)
    script = captured["executor"]._executor._make_submission_file_text("python -m submitit.core._submit", "uid")
    for line in ("#SBATCH --partition=gpu", "#SBATCH --gpus-per-node=1", "#SBATCH --cpus-per-task=6",
                 "#SBATCH --mem=32GB", "#SBATCH --time=720", "export MUJOCO_GL=egl",
                 "export OMP_NUM_THREADS=6"):
        assert line in script, (line, script)
    assert captured["executor"]._executor.parameters.get("array_parallelism", 64) == 64


def test_recommended_runs_paper_mains_grid_with_the_recommended_objective():
    jobs = sweep_jobs("experiment=recommended")
    assert len(jobs) == len(TASKS) * len(SEEDS)
    assert {job_values(job)["task"] for job in jobs} == set(TASKS)
    cfg = compose_cfg(*jobs[0])
    validate(cfg)
    assert cfg.objective._target_.endswith("BarlowTwinsObjective") and cfg.objective.form == "r2"
    assert cfg.background == compose_cfg("experiment=paper_main").background
    assert cfg.trainer.steps == compose_cfg("experiment=paper_main").trainer.steps
