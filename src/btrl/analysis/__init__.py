"""Analysis of run directories: load metrics into a DataFrame, statistics over seeds, the report's figures."""

from btrl.analysis.plots import (
    ablation_filename,
    objective_colors,
    plot_ablation,
    plot_aggregate,
    plot_returns,
    save_all,
)
from btrl.analysis.reference import load_reference, reference_curves
from btrl.analysis.runs import (
    ablation_keys,
    ablation_runs,
    eval_returns,
    figures_dir,
    find_results,
    find_run_dirs,
    load_runs,
    override_keys,
    read_metrics,
    read_run_info,
    runs_table,
)
from btrl.analysis.stats import (
    aggregate,
    bootstrap_mean_band,
    final_returns,
    iqm,
    mean_and_band,
    normalize_scores,
    stratified_bootstrap_ci,
)

__all__ = [
    "ablation_filename", "ablation_keys", "ablation_runs", "aggregate", "bootstrap_mean_band", "eval_returns",
    "figures_dir", "final_returns", "find_results", "find_run_dirs", "iqm", "load_reference", "load_runs",
    "mean_and_band", "normalize_scores", "objective_colors", "override_keys", "plot_ablation",
    "plot_aggregate", "plot_returns", "read_metrics", "read_run_info", "reference_curves", "runs_table",
    "save_all", "stratified_bootstrap_ci",
]
