"""Write notebooks/plot_returns.ipynb and notebooks/ablations.ipynb (no outputs) with nbformat."""

import sys
from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

SETUP = '''\
%matplotlib inline
import os

from IPython.display import display

from btrl.analysis import {imports}
from btrl.analysis.stats import N_BOOT

# Relative paths are also tried from the project root (this kernel starts in notebooks/).
results = find_results(os.environ.get("BTRL_RESULTS"))  # default: newest sweep under multirun/
figures = figures_dir(os.environ.get("BTRL_FIGURES"))  # default: figures/ at the project root
n_boot = int(os.environ.get("BTRL_N_BOOT", N_BOOT))  # bootstrap samples per band and interval
df = load_runs(results)
print(f"{{results}}: {{df['run'].nunique()}} runs; figures go to {{figures}}")
runs_table(df)'''

RETURNS = [
    new_markdown_cell(
        "# Return curves and aggregate scores\n\n"
        "Figure 5.1 of the report: evaluation return against environment steps for each objective (mean over "
        "seeds, 95% bootstrap band), with published curves of the matching setting dashed. Then the "
        "interquartile mean of final returns normalised by 1000, with stratified-bootstrap CIs, and the "
        "probability of improvement P(X > Y) between objectives (Agarwal et al., 2021, through rliable).\n\n"
        "Set `BTRL_RESULTS` to a results folder (default: the newest sweep under `multirun/`) and "
        "`BTRL_FIGURES` to where the PNGs go (default: `figures/`); `BTRL_N_BOOT` sets the bootstrap samples "
        "(default 2000; fewer for a quick look)."),
    new_code_cell(SETUP.format(imports="aggregate, figures_dir, find_results, improvement_probabilities, "
                                       "load_runs, plot_aggregate, plot_improvement, plot_returns, runs_table")),
    new_markdown_cell("## Figure 5.1: evaluation return vs environment steps"),
    new_code_cell('fig = plot_returns(df, reference=True, n_boot=n_boot)\n'
                  'fig.savefig(figures / "returns.png", dpi=120, bbox_inches="tight")\n'
                  'display(fig)'),
    new_markdown_cell("## Aggregate: normalised final return across tasks and seeds"),
    new_code_cell('fig = plot_aggregate(df, n_boot=n_boot)\n'
                  'fig.savefig(figures / "aggregate.png", dpi=120, bbox_inches="tight")\n'
                  'display(fig)\n'
                  'aggregate(df, metrics=("iqm", "mean", "median"), n_boot=n_boot)'),
    new_markdown_cell("## Probability of improvement\n\n"
                      "P(X > Y): the probability that a run of X ends with a higher eval return than a run of Y on "
                      "the same task, averaged over tasks; 0.5 is no difference. The interval is a stratified "
                      "bootstrap over runs."),
    new_code_cell('table = improvement_probabilities(df, n_boot=n_boot)\n'
                  'if len(table):\n'
                  '    fig = plot_improvement(df, n_boot=n_boot)\n'
                  '    fig.savefig(figures / "probability_of_improvement.png", dpi=120, bbox_inches="tight")\n'
                  '    display(fig)\n'
                  'else:\n'
                  '    print("one objective only: nothing to compare")\n'
                  'table'),
]

ABLATIONS = [
    new_markdown_cell(
        "# Ablations\n\n"
        "Figures 5.2–5.4 of the report: one line per value of each override key that the sweep varies "
        "(e.g. `objective.proj_dim`, `objective.weight`, `objective.lambd`), other varied keys held at "
        "their most common value; mean over seeds with 95% bootstrap bands, and the IQM / mean of "
        "normalised final returns per value.\n\n"
        "Set `BTRL_RESULTS` to a results folder (default: the newest sweep under `multirun/`) and "
        "`BTRL_FIGURES` to where the PNGs go (default: `figures/`); `BTRL_N_BOOT` sets the bootstrap samples "
        "(default 2000; fewer for a quick look)."),
    new_code_cell(SETUP.format(imports="ablation_filename, ablation_keys, ablation_runs, aggregate, figures_dir, "
                                       "find_results, load_runs, plot_ablation, runs_table")),
    new_code_cell('keys = ablation_keys(df)\nprint("ablation keys:", ", ".join(keys) or "none in this data")'),
    new_code_cell('for key in keys:\n'
                  '    fig = plot_ablation(df, key, n_boot=n_boot)\n'
                  '    fig.savefig(figures / ablation_filename(key), dpi=120, bbox_inches="tight")\n'
                  '    display(fig)\n'
                  '    display(aggregate(ablation_runs(df, key), by=[key], metrics=("iqm", "mean"), n_boot=n_boot))'),
]


def write(path: Path, cells: list) -> None:
    nb = new_notebook(cells=cells, metadata={
        "kernelspec": {"name": "python3", "display_name": "Python 3 (ipykernel)", "language": "python"},
        "language_info": {"name": "python"}})
    for i, cell in enumerate(nb.cells):
        cell["id"] = f"cell-{i}"  # stable ids keep diffs of regenerated notebooks small
    nbformat.validate(nb)
    nbformat.write(nb, path)
    print(path)


if __name__ == "__main__":
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "notebooks")
    write(out / "plot_returns.ipynb", RETURNS)
    write(out / "ablations.ipynb", ABLATIONS)
