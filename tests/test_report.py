"""`btrl-report` (`make figures`): the pages' tables are the data's, a stale one is named, every figure a page shows
is drawn into a fresh folder, and the results files keep their layout."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from btrl.analysis import report, results
from cli import python

ROOT = Path(__file__).resolve().parents[1]


def run_report(*args: str) -> subprocess.CompletedProcess:
    return python("-m", "btrl.analysis.report", *args, timeout=900)


def test_every_table_in_the_pages_matches_the_results():
    proc = run_report("--check")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "all tables match" in proc.stdout and "all figures match" in proc.stdout
    # The pages do hold generated tables: the README's two and the docs' results.
    pages = {p.name: p.read_text() for p in report.pages(ROOT)}
    assert "<!-- table: presets -->" in pages["README.md"] and "<!-- table: headline -->" in pages["README.md"]
    assert sum(text.count("<!-- table: ") for text in pages.values()) >= 20


def make_project(tmp_path: Path, page: str) -> Path:
    """A project root with one page and a copy of the results."""
    root = tmp_path / "project"
    (root / "docs").mkdir(parents=True)
    shutil.copytree(ROOT / "results", root / "results")
    (root / "README.md").write_text(page)
    return root


def test_a_table_is_rewritten_from_the_data_and_a_stale_one_is_named(tmp_path):
    page = ("# t\n\ntext\n\n<!-- table: random_baseline -->\n| old |\n<!-- /table -->\n\n"
            "<!-- table: learn_check rows=v3_best_clean policy=sample -->\n<!-- /table -->\nend\n")
    root = make_project(tmp_path, page)
    stale = report.check(root, report.Results(root / "results"))
    assert stale == ["README.md: table random_baseline",
                     "README.md: table learn_check rows=v3_best_clean policy=sample"]
    assert report.main(["--root", str(root), "--no-figures"]) == 0
    text = (root / "README.md").read_text()
    assert text.startswith("# t\n\ntext\n\n<!-- table: random_baseline -->\n| task |") and text.endswith("end\n")
    assert "| cartpole_swingup | clean | 100 | 46.6 ± 34.7 | 40.4–53.8 | 139.9 |" in text
    # The learn-check line is the statistics of the stored evaluations: the final of each seed, the goal count.
    data = results.load("learn_check", root / "results")
    runs = [r for r in data["runs"] if r["row"] == "v3_best_clean" and r["policy"] == "sample"]
    finals = [sum(r["evals"][-2:]) / 2 for r in runs]
    assert ", ".join(f"{f:.1f}" for f in finals) in text
    assert f"| {sum(f >= 3 * 46.63157922712363 for f in finals)} / {len(runs)} |" in text
    assert report.check(root, report.Results(root / "results")) == []
    # A changed evaluation in the data makes that table stale, and only that one.
    runs[0]["evals"][-1] += 50.0
    results.save("learn_check", data, root / "results")
    assert report.check(root, report.Results(root / "results")) == [
        "README.md: table learn_check rows=v3_best_clean policy=sample"]
    proc = python("-m", "btrl.analysis.report", "--check", "--root", root)
    assert proc.returncode == 1 and "differs from the data: README.md: table learn_check" in proc.stdout


def test_bad_table_names_and_arguments_fail_clearly(tmp_path):
    res = report.Results()
    with pytest.raises(ValueError, match="unknown table 'nope'; valid: learn_check"):
        report.render_table(res, "nope")
    with pytest.raises(ValueError, match="is not key=value"):
        report.render_table(res, "learn_check", " rows")
    with pytest.raises(ValueError, match="no generator for figure x.png"):
        report.figure_maker("x.png", res)
    with pytest.raises(ValueError, match="no learn-check row 'nope'"):
        report.figure_maker("learn_check_nope.png", res)
    with pytest.raises(FileNotFoundError, match="no results file"):
        results.load("nope")


@pytest.mark.slow
def test_make_figures_draws_every_figure_the_pages_show_into_a_fresh_folder(tmp_path):
    out = tmp_path / "figures"
    proc = run_report("--figures", str(out), "--no-tables")  # the tables: test_every_table_in_the_pages_...
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    shown = report.shown_figures(report.pages(ROOT))
    assert shown and {p.name for p in out.iterdir()} == set(shown)
    assert all((out / name).stat().st_size > 5_000 for name in shown)
    # Only figures a page shows are kept in the repository, and every shown one is there.
    assert {p.name for p in (ROOT / "docs" / "figures").glob("*.png")} == set(shown)
    assert "tables rewritten" not in proc.stdout
    refused = run_report("--no-figures", "--no-tables")
    assert refused.returncode == 2 and "nothing to do" in refused.stderr


def test_a_figure_is_stamped_with_its_data_and_check_names_one_drawn_from_older_results(tmp_path):
    from PIL import Image

    page = "# t\n\n![curves](figures/learn_check_v3_best_clean.png)\n"
    root = make_project(tmp_path, page)
    figure = root / "docs" / "figures" / "learn_check_v3_best_clean.png"
    assert report.check_figures(root, report.Results(root / "results")) == [
        "docs/figures/learn_check_v3_best_clean.png: missing"]
    assert report.main(["--root", str(root), "--no-tables"]) == 0
    # the stamp names what the figure read (its runs, the random baseline it is drawn against), nothing else
    res = report.Results(root / "results")
    assert report.png_stamp(figure) == {"learn_check": res.digest("learn_check"),
                                        "random_baseline": res.digest("random_baseline")}
    assert Image.open(figure).size[0] > 100  # still a PNG any reader opens
    assert report.check_figures(root, res) == []
    # another study's change leaves it alone; a change to its own data makes it stale, until it is drawn again
    results.save("representation", {**results.load("representation", root / "results"), "x": 1}, root / "results")
    assert report.check_figures(root, report.Results(root / "results")) == []
    data = results.load("learn_check", root / "results")
    data["runs"][0]["evals"][-1] += 1.0
    results.save("learn_check", data, root / "results")
    assert report.check_figures(root, report.Results(root / "results")) == [
        "docs/figures/learn_check_v3_best_clean.png: drawn from an older results/learn_check.json"]
    proc = python("-m", "btrl.analysis.report", "--check", "--root", root)
    assert proc.returncode == 1 and "1 figure(s) differ" in proc.stdout
    assert report.main(["--root", str(root), "--no-tables"]) == 0
    assert report.check_figures(root, report.Results(root / "results")) == []
    # a figure that btrl-report did not draw has no record of its data
    Image.new("RGB", (8, 8)).save(figure)
    assert report.check_figures(root, report.Results(root / "results")) == [
        "docs/figures/learn_check_v3_best_clean.png: no stamp (not drawn by btrl-report)"]


def test_results_files_keep_one_layout_and_merge_by_key(tmp_path):
    for name in results.studies():  # every file as save() writes it: a record per line, nothing reordered
        path = ROOT / "results" / f"{name}.json"
        assert results.dumps(json.loads(path.read_text())) == path.read_text(), name
    header = {"schema": "x"}
    results.merge_rows("s", [{"k": 1, "v": 1}, {"k": 2, "v": 2}], key=lambda r: r["k"], directory=tmp_path,
                       header=header)
    results.merge_rows("s", [{"k": 2, "v": 20}, {"k": 3, "v": 3}], key=lambda r: r["k"], directory=tmp_path)
    data = results.load("s", tmp_path)
    assert data["schema"] == "x" and data["rows"] == [{"k": 1, "v": 1}, {"k": 2, "v": 20}, {"k": 3, "v": 3}]
    assert (tmp_path / "s.json").read_text().count("\n") == 1 + 1 + 1 + 3 + 1 + 1  # {, schema, rows:, 3, ], }


def _probe_row(variant: str, updates: int, seed: int, r2: float, task: str = "cartpole_swingup",
               background: str = "builtin") -> dict:
    return {"variant": variant, "task": task, "background": background, "seed": seed, "target": "state",
            "updates": updates, "r2_mean": r2}


def test_the_curve_figure_draws_variants_probed_past_500_updates_with_none_and_the_controls(tmp_path):
    rows = [_probe_row("none", 500, 0, 0.0), _probe_row("dreamer", 500, 0, 0.3),  # one count: not a curve
            _probe_row("oracle_w10", 500, 0, 0.15), _probe_row("oracle_w10", 2000, 0, 0.6),
            _probe_row("oracle_w10", 2000, 1, 0.62), _probe_row("none_r100", 2000, 0, 0.13),
            _probe_row("actions@50", 0, 0, 0.10), _probe_row("oracle_w10", 2000, 0, 0.9, background="none")]
    res = {"representation": {"rows": rows}, "learn_check": {"rows": {}, "runs": []}}
    kept = report._curve_rows(res, "cartpole_swingup", "builtin")
    assert sorted({r["variant"] for r in kept}) == ["actions@50", "none", "none_r100", "oracle_w10"]
    assert all(r["background"] == "builtin" for r in kept)
    path = tmp_path / "representation_curves_cartpole_swingup_builtin.png"
    report.figure_maker(path.name, res)(path)
    assert path.stat().st_size > 10_000
    with pytest.raises(ValueError, match="no representation rows of a task x background 'walker_walk_builtin'"):
        report.figure_maker("representation_curves_walker_walk_builtin.png", res)
    # ablation variants stay out of the curves; a background with "_" in its name resolves
    rows += [dict(_probe_row("btrl_w0.1", 2000, 0, 0.4), overrides=["objective=btrl", "objective.weight=0.1"]),
             _probe_row("oracle_w10", 500, 0, 0.1, background="my_videos"),
             _probe_row("oracle_w10", 2000, 0, 0.5, background="my_videos")]
    assert "btrl_w0.1" not in {r["variant"] for r in report._curve_rows(res, "cartpole_swingup", "builtin")}
    report.figure_maker("representation_curves_cartpole_swingup_my_videos.png", res)(tmp_path / "mine.png")
    assert (tmp_path / "mine.png").stat().st_size > 10_000


def test_the_improvement_table_is_rliables_probability_between_the_groups_finals():
    res = report.Results()
    text = report.render_table(res, "learn_check_improvement", " rows=none_r100_natural,btrl_r2_r100_natural "
                               "policy=mean")
    (line,) = [x for x in text.splitlines() if x.startswith("| `none`")]
    finals = {}
    for name in ("none_r100_natural", "btrl_r2_r100_natural"):
        finals[name] = [report.learncheck.final(r["evals"]) for r in res["learn_check"]["runs"]
                        if r["row"] == name and r["policy"] == "mean"]
    x, y = finals["none_r100_natural"], finals["btrl_r2_r100_natural"]
    by_hand = sum((a > b) + 0.5 * (a == b) for a in x for b in y) / (len(x) * len(y))  # Mann-Whitney U / (n m)
    point, low, high = (float(v) for v in line.split("|")[5].replace("[", "").replace("]", "").replace(",", "")
                        .split())
    assert point == pytest.approx(by_hand, abs=0.005) and low <= point <= high
    assert 0 <= low and high <= 1
    with pytest.raises(ValueError, match="needs two groups"):
        report.render_table(res, "learn_check_improvement", " rows=none_r100_natural policy=mean")


def test_the_representation_table_reads_each_row_against_the_best_action_control_when_asked():
    rows = [dict(_probe_row("none", 500, 0, 0.67, task="cheetah_run"), data="random", final_loss=1.0),
            dict(_probe_row("none", 500, 1, 0.71, task="cheetah_run"), data="random", final_loss=1.0),
            dict(_probe_row("actions@15", 0, 0, 0.69, task="cheetah_run"), data="random", final_loss=0.0),
            dict(_probe_row("actions@50", 0, 0, 0.60, task="cheetah_run"), data="random", final_loss=0.0)]
    res = {"representation": {"rows": rows}, "learn_check": {"rows": {}, "runs": []}}
    plain = report.render_table(res, "representation", " updates=500 variants=none,actions@15,actions@50")
    assert "best actions@W" not in plain
    text = report.render_table(res, "representation", " updates=500 variants=none,actions@15,actions@50 controls=yes")
    (line,) = [x for x in text.splitlines() if x.startswith("| none |")]
    # natural: mean 0.69 minus the best control 0.69 (actions@15), seeds 0.67 and 0.71 around it
    assert line.rstrip(" |").endswith("+0.00 (-0.02–+0.02)")
    # rows come in the order the variants are named
    reordered = report.render_table(res, "representation", " updates=500 variants=actions@50,none")
    assert [x.split("|")[1].strip() for x in reordered.splitlines()[2:]] == ["actions@50", "none"]
    with pytest.raises(ValueError, match="controls must be yes or no"):
        report.render_table(res, "representation", " updates=500 controls=1")


def test_the_update_count_tables_keep_to_the_random_dataset_and_a_policy_one_has_its_own():
    """A policy dataset's rows (and its action controls) stay out of `representation updates=N` and its figure,
    which are the random-action dataset's; `representation_natural data=policy:<run>` shows them."""
    policy = "policy:best_run"
    rows = [dict(_probe_row("none", 500, 0, 0.10), data="random", final_loss=1.0),
            dict(_probe_row("none", 500, 0, 0.50), data=policy, final_loss=1.0),
            dict(_probe_row("actions@50", 0, 0, 0.10), data="random", final_loss=0.0),
            dict(_probe_row("actions@50", 0, 0, 0.35), data=policy, final_loss=0.0)]
    res = {"representation": {"rows": rows}, "learn_check": {"rows": {}, "runs": []}}
    kept = report._repr_rows(res, "500")
    assert sorted((r["variant"], r["data"]) for r in kept) == [("actions@50", "random"), ("none", "random")]
    text = report.render_table(res, "representation", " updates=500")
    assert "policy" not in text and "| none |" in text
    assert {r["data"] for r in report._repr_rows(res, "500", data=policy)} == {policy}
    natural = report.render_table(res, "representation_natural", f" updates=500 data={policy}")
    assert "0.50 (0.50–0.50)" in natural and "0.10" not in natural
