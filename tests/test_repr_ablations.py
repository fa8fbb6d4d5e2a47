"""The report's BTRL ablations asked of the latent: bench_repr's `--ablations` grid composes with the values it
names, the rows find their place on each axis, and the table and figure come out of results rows."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from btrl.analysis import report
from btrl.analysis.representation import (REPORT_ABLATIONS, ablation_floor, ablation_points, ablation_table,
                                          ablation_value, is_ablation, plot_ablations, reward_scale_of)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_repr  # noqa: E402


def test_the_report_optima_are_btrl_defaults_and_every_ablation_variant_composes_with_its_value():
    defaults = bench_repr.compose(["objective=btrl"]).objective
    assert {k: defaults[k] for k in REPORT_ABLATIONS} == {k: best for k, (best, _) in REPORT_ABLATIONS.items()}
    args = bench_repr.parse_args(["--ablations"])
    # none (the floor), plain btrl (the optimum of all three axes), then one changed key per variant
    assert args.variants[:2] == ["none", "btrl"]
    labels = [bench_repr.parse_variant(v)[0] for v in args.variants]
    assert labels == ["none", "btrl", "btrl_w0.01", "btrl_w0.1", "btrl_w1", "btrl_w10", "btrl_lambda0.001",
                      "btrl_lambda0.1", "btrl_proj200"]
    for spec in args.variants[2:]:
        _, overrides = bench_repr.parse_variant(spec)
        key, value = overrides[1].removeprefix("objective.").split("=")
        cfg = bench_repr.compose(overrides).objective
        assert cfg[key] == pytest.approx(float(value))
        assert all(cfg[k] == best for k, (best, _) in REPORT_ABLATIONS.items() if k != key)
    # given variants stay and come first; the ablation's are not repeated
    assert bench_repr.parse_args(["--ablations", "--variants", "btrl", "tpc"]).variants[:3] == [
        "btrl", "tpc", "btrl_w0.01:objective=btrl,objective.weight=0.01"]
    # at reward x 100 every variant is scaled, the floor too, and the rows sit on the same axes as at scale 1
    scaled = bench_repr.grid_variants(bench_repr.parse_args(["--ablations", "--reward-scales", "100"]))
    assert [label for label, _ in scaled] == [f"{label}_r100" for label in labels]
    for (label, overrides), plain in zip(scaled, labels):
        row = _row(label, overrides, 0, 0.0)
        assert reward_scale_of(row) == 100 and is_ablation(row) == (plain not in ("none", "btrl"))
    assert bench_repr.parse_args([]).variants == list(bench_repr.DEFAULT_VARIANTS)
    # a variant given and generated (or given twice) trains once; one label with two meanings is an error
    assert bench_repr.parse_args(["--ablations", "--variants", "btrl:objective=btrl"]).variants.count("btrl") == 0
    assert len(bench_repr.parse_args(["--ablations", "--variants", "none", "none"]).variants) == len(labels)
    with pytest.raises(SystemExit):
        bench_repr.parse_args(["--variants", "btrl_w1:objective=btrl,objective.weight=1", "--ablations",
                               "--variants", "btrl_w1:objective=btrl,objective.weight=2"])


def _row(variant: str, overrides: list[str], seed: int, r2: float, updates: int = 2000,
         task: str = "cheetah_run", background: str = "builtin", data: str = "random") -> dict:
    return {"variant": variant, "overrides": overrides, "task": task, "background": background, "seed": seed,
            "target": "state", "updates": updates, "r2_mean": r2, "data": data}


def _ablation_rows() -> list[dict]:
    rows = []
    for seed, shift in ((0, 0.0), (1, 0.1)):
        rows += [_row("btrl", ["objective=btrl"], seed, 0.3 + shift),
                 _row("btrl_w0.1", ["objective=btrl", "objective.weight=0.1"], seed, 0.5 + shift),
                 _row("btrl_w1", ["objective=btrl", "objective.weight=1"], seed, -0.1 + shift),
                 _row("btrl_lambda0.1", ["objective=btrl", "objective.lambd=0.1"], seed, 0.2 + shift),
                 _row("none", ["objective=none"], seed, 0.25),
                 # not on any axis: another override, another objective, another update count
                 _row("btrl_prior", ["objective=btrl", "objective.target=prior"], seed, 0.9),
                 _row("btrl_r100", ["objective=btrl", "model.reward_scale=100"], seed, 0.9),
                 _row("btrl_r2", ["objective=btrl_r2"], seed, 0.9),
                 _row("btrl_w0.1", ["objective=btrl", "objective.weight=0.1"], seed, 0.9, updates=500)]
    # leakage (the background probe) of the default and of none, for one seed each
    rows += [dict(_row("btrl", ["objective=btrl"], 0, 0.2), target="background"),
             dict(_row("none", ["objective=none"], 0, 0.6), target="background")]
    return rows + [_row("actions@15", [], 0, 0.69, updates=0)]


def _scaled_rows() -> list[dict]:
    """A cartpole ablation at reward x 100 on a policy's episodes: its own setting, floor and control."""
    policy, r100 = "policy:run_a", "model.reward_scale=100"
    rows = []
    for seed in (0, 1):
        rows += [_row("btrl_r100", ["objective=btrl", r100], seed, 0.5 + seed / 10, task="cartpole_swingup",
                      data=policy),
                 _row("btrl_w0.1_r100", ["objective=btrl", "objective.weight=0.1", r100], seed, 0.2,
                      task="cartpole_swingup", data=policy),
                 _row("none_r100", ["objective=none", r100], seed, 0.45, task="cartpole_swingup", data=policy),
                 # the floor of another setting: scale 1, and scale 100 on the random dataset
                 _row("none", ["objective=none"], seed, 0.05, task="cartpole_swingup", data=policy),
                 _row("none_r100", ["objective=none", r100], seed, 0.01, task="cartpole_swingup")]
    return rows + [_row("actions@50", [], 0, 0.35, updates=0, task="cartpole_swingup", data=policy)]


def test_a_row_sits_on_an_axis_only_when_it_is_plain_btrl_with_at_most_that_key_changed():
    assert ablation_value(_row("btrl", ["objective=btrl"], 0, 0), "weight") == 0.001
    assert ablation_value(_row("btrl", ["objective=btrl"], 0, 0), "proj_dim") == 1000
    weight = _row("w", ["objective=btrl", "objective.weight=0.1"], 0, 0)
    assert ablation_value(weight, "weight") == 0.1
    assert ablation_value(weight, "lambd") is None  # a changed weight is not the λ axis' optimum
    assert ablation_value(_row("p", ["objective=btrl", "objective.target=prior"], 0, 0), "weight") is None
    assert ablation_value(_row("n", ["objective=none"], 0, 0), "weight") is None
    # an optimum written out is plain BTRL: on every axis, and no ablation row
    explicit = _row("b", ["objective=btrl", "objective.weight=0.001"], 0, 0)
    assert [ablation_value(explicit, k) for k in REPORT_ABLATIONS] == [0.001, 0.01, 1000]
    assert not is_ablation(explicit) and is_ablation(weight)
    # a reward scale is the setting, not a change of BTRL: plain BTRL at x100 is on every axis and no ablation row
    scaled = _row("btrl_r100", ["objective=btrl", "model.reward_scale=100"], 0, 0)
    assert ablation_value(scaled, "weight") == 0.001 and reward_scale_of(scaled) == 100 and not is_ablation(scaled)
    scaled_weight = _row("btrl_w0.1_r100", ["objective=btrl", "objective.weight=0.1", "model.reward_scale=100"], 0, 0)
    assert ablation_value(scaled_weight, "weight") == 0.1 and is_ablation(scaled_weight)
    assert reward_scale_of(weight) == 1


def test_ablation_points_table_and_figure_from_rows(tmp_path):
    rows = _ablation_rows()
    points = ablation_points(rows, 2000)
    assert list(points) == [("cheetah_run", "builtin", 1.0, "random")]  # btrl_r100 alone makes no x100 axis
    weight = points["cheetah_run", "builtin", 1.0, "random"]["weight"]
    assert [(v, round(m, 3), n) for v, m, _, _, n in weight] == [(0.001, 0.35, 2), (0.1, 0.55, 2), (1.0, -0.05, 2)]
    assert weight[0][2:4] == pytest.approx((0.3, 0.4))  # min-max over the seeds
    assert [p[0] for p in points["cheetah_run", "builtin", 1.0, "random"]["lambd"]] == [0.01, 0.1]
    assert "proj_dim" not in points["cheetah_run", "builtin", 1.0, "random"]  # the default row alone is none
    assert ablation_points(rows, 500) == {}  # one point per axis at 500
    # the same run under a second label counts as its seed once
    twice = ablation_points(rows + [dict(rows[0], variant="btrl_again")], 2000)
    assert twice["cheetah_run", "builtin", 1.0, "random"]["weight"][0][4] == 2
    text = ablation_table(rows, 2000)
    assert ("| weight | 0.001 | cheetah_run | builtin | 1 | random | 0.35 (0.30–0.40) | 2 | 0.25 "
            "| 0.69 (`actions@15`) | 0.20 | 0.60 | best 0.001, collapse above 1 |") in text
    assert ("| lambd | 0.1 | cheetah_run | builtin | 1 | random | 0.25 (0.20–0.30) | 2 | 0.25 "
            "| 0.69 (`actions@15`) | – | 0.60 |  |") in text  # no leakage probed for that value
    path = tmp_path / "ablation.png"
    plot_ablations(rows, path, 2000)
    assert path.stat().st_size > 20_000
    with pytest.raises(ValueError, match="no ablation rows"):
        plot_ablations(rows, path, 500)
    with pytest.raises(ValueError, match="no ablation rows at 500"):  # named before anything is drawn
        report.figure_maker("representation_ablation_500.png", {"representation": {"rows": rows},
                                                                 "learn_check": {"rows": {}, "runs": []}})
    # btrl-report: the same table and figure from a results file's rows
    res = {"representation": {"rows": rows}, "learn_check": {"rows": {}, "runs": []}}
    assert report.render_table(res, "representation_ablation", " updates=2000").strip() == text
    report.figure_maker("representation_ablation_2000.png", res)(tmp_path / "from_report.png")
    assert (tmp_path / "from_report.png").stat().st_size > 20_000


def test_an_ablation_at_a_reward_scale_on_a_policy_dataset_has_its_own_setting_floor_and_panel(tmp_path):
    rows = _ablation_rows() + _scaled_rows()
    points = ablation_points(rows, 2000)
    setting = ("cartpole_swingup", "builtin", 100.0, "policy:run_a")
    assert list(points) == [("cartpole_swingup", "builtin", 100.0, "policy:run_a"),
                            ("cheetah_run", "builtin", 1.0, "random")]
    assert [(v, round(m, 3), n) for v, m, _, _, n in points[setting]["weight"]] == [(0.001, 0.55, 2), (0.1, 0.2, 2)]
    # the floor is none at the same scale on the same dataset, not scale 1's (0.05) nor the random set's (0.01)
    assert ablation_floor(rows, setting, 2000) == pytest.approx(0.45)
    assert ablation_floor(rows, ("cartpole_swingup", "builtin", 100.0, "random"), 2000) == pytest.approx(0.01)
    assert ablation_floor(rows, ("cartpole_swingup", "builtin", 10.0, "random"), 2000) is None
    text = ablation_table(rows, 2000)
    assert ("| weight | 0.1 | cartpole_swingup | builtin | 100 | policy:run_a | 0.20 (0.20–0.20) | 2 | 0.45 "
            "| 0.35 (`actions@50`) | – | – |  |" in text)
    # the ablation rows stay out of the main tables; plain btrl_r100 stays in
    res = {"representation": {"rows": rows}, "learn_check": {"rows": {}, "runs": []}}
    shown = {r["variant"] for r in report._repr_rows(res, "2000", data="policy:run_a")}
    assert "btrl_r100" in shown and "btrl_w0.1_r100" not in shown
    path = tmp_path / "ablation.png"
    plot_ablations(rows, path, 2000)  # two rows of panels
    from PIL import Image
    assert Image.open(path).size[1] > 1.8 * 3.4 * 90


def test_model_overrides_are_in_the_rows_overrides_and_a_label_stored_with_others_is_refused(tmp_path):
    args = bench_repr.parse_args(["--variants", "none", "--reward-scales", "1", "100",
                                  "--model-overrides", "model.free_nats=1.0"])
    variants = bench_repr.grid_variants(args)
    assert variants == [("none", ["objective=none", "model.free_nats=1.0"]),
                        ("none_r100", ["objective=none", "model.reward_scale=100", "model.free_nats=1.0"])]
    out = tmp_path / "representation.json"
    bench_repr.check_labels(variants, out)  # no file yet: nothing to clash with
    out.write_text('{"rows": [' + ", ".join(
        f'{{"variant": "{label}", "overrides": {list(o)!r}}}'.replace("'", '"') for label, o in
        [("none", ["objective=none"]), ("tpc", ["objective=tpc"])]) + "]}")
    # none's rows were made without the extra override: merging would replace them under the same label
    with pytest.raises(SystemExit, match="has variant 'none' with overrides"):
        bench_repr.check_labels(variants, out)
    bench_repr.check_labels([("none", ["objective=none"]), ("tpc", ["objective=tpc"]), ("new", [])], out)
