"""Figure 4's drawing rules: stable method styles, the return-axis choice, seed statistics."""

import json

import numpy as np
import pytest

from experiments.plot import (
    SYMLOG_SPAN,
    mean_and_error,
    method_style,
    methods_with_results,
    plot_task,
    return_scale,
)


def test_method_style_is_fixed_by_the_registry_not_by_what_has_results():
    from autosafe_jax.methods import method_names

    styles = [method_style(m) for m in method_names()[:10]]
    assert len({s["color"] for s in styles}) == len(styles)
    assert method_style("simplex") == method_style("simplex")
    assert method_style("autosafe")["linewidth"] > method_style("sac")["linewidth"]


def test_return_axis_is_symlog_only_for_negative_returns_spanning_more_than_the_span():
    glucose_like = [np.array([-800.0, -12.0, -11.7]), np.array([-60.0, -4.5])]
    assert return_scale(glucose_like) == "symlog"
    assert return_scale([np.array([-10.0, -10.0 * SYMLOG_SPAN * 0.9])]) == "linear"
    assert return_scale([np.array([200.0, 466.0]), np.array([-3.0, 300.0])]) == "linear"
    assert return_scale([np.array([-5.0, 0.0])]) == "symlog"


def test_mean_and_error_over_seeds():
    values = np.array([[1.0, 2.0], [3.0, 6.0]])
    mean, error = mean_and_error(values)
    np.testing.assert_allclose(mean, [2.0, 4.0])
    np.testing.assert_allclose(error, [1.0, 2.0])
    np.testing.assert_array_equal(mean_and_error(values[:1])[1], [0.0, 0.0])


def test_plot_orders_methods_by_registry_and_raises_without_results(tmp_path):
    with pytest.raises(SystemExit, match="no results"):
        (tmp_path / "cartpole").mkdir()
        plot_task("cartpole", tmp_path)
    for method, offset in (("simplex", 0.0), ("my-variant", 9.0), ("sac", 50.0)):
        run = tmp_path / "cartpole" / method
        run.mkdir()
        rows = [
            {
                "chunk": c,
                "seed": s,
                "seed_index": s,
                "step": 1000 * (c + 1),
                "lam_mean": 0.0,
                "T_mean": 0.0,
                "eval_return": offset + c + s,
                "train_violations": c,
            }
            for c in range(3)
            for s in range(2)
        ]
        (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (tmp_path / "cartpole" / "unfinished").mkdir()
    variant = tmp_path / "cartpole" / "autosafe@x_goal=0.2"  # an E.6 run: not a Figure 4 line
    variant.mkdir()
    (variant / "metrics.jsonl").write_text(
        (tmp_path / "cartpole" / "sac" / "metrics.jsonl").read_text()
    )
    assert methods_with_results(tmp_path / "cartpole") == ["sac", "simplex", "my-variant"]
    target = plot_task("cartpole", tmp_path, tmp_path / "fig.png")
    assert target.stat().st_size > 10_000


def test_publish_copies_variant_runs_but_tables_only_the_methods(tmp_path):
    from experiments.publish import publish_task, summary_kind

    rows = [
        {"chunk": c, "seed": s, "seed_index": s, "step": 1000 * (c + 1), "eval_return": 10.0 * c}
        | {"train_violations": c, "lam_mean": 0.0, "T_mean": 0.0}
        for c in range(2)
        for s in range(2)
    ]
    for name in ("autosafe", "autosafe@x_goal=0.2"):
        run = tmp_path / "runs" / "cartpole" / name
        run.mkdir(parents=True)
        (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    docs = tmp_path / "docs"
    published = publish_task("cartpole", tmp_path / "runs", docs)
    assert published == {"autosafe": False, "autosafe@x_goal=0.2": False}
    assert (docs / "cartpole" / "autosafe@x_goal=0.2" / "metrics.jsonl").exists()
    table = summary_kind(docs / "cartpole")
    assert "x_goal" not in table and table.count("AutoSafe") == 1
