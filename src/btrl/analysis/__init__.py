"""Analysis of run directories: load metrics into a DataFrame, statistics over seeds, the report's figures."""

from btrl.analysis.plots import (
    ablation_filename,
    objective_colors,
    plot_ablation,
    plot_aggregate,
    plot_improvement,
    plot_returns,
    save_all,
)
from btrl.analysis.reference import load_reference, reference_curves, reference_summary
from btrl.analysis.runs import (
    ablation_keys,
    ablation_runs,
    eval_returns,
    figures_dir,
    find_results,
    find_run_dirs,
    load_runs,
    override_keys,
    project_root,
    read_metrics,
    read_run_info,
    runs_table,
)
from btrl.analysis.stats import (
    aggregate,
    bootstrap_mean_band,
    final_returns,
    improvement_probabilities,
    iqm,
    mean_and_band,
    normalize_scores,
    probability_of_improvement,
    stratified_bootstrap_ci,
)

__all__ = [
    "ablation_filename", "ablation_keys", "ablation_runs", "aggregate", "bootstrap_mean_band", "eval_returns",
    "figures_dir", "final_returns", "find_results", "find_run_dirs", "improvement_probabilities", "iqm",
    "load_reference", "load_runs", "mean_and_band", "normalize_scores", "objective_colors", "override_keys",
    "plot_ablation", "plot_aggregate", "plot_improvement", "plot_returns", "probability_of_improvement",
    "project_root", "read_metrics", "read_run_info", "reference_curves", "reference_summary", "runs_table",
    "save_all", "stratified_bootstrap_ci",
]
