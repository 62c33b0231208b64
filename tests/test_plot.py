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

    # an ablation method of the registry stays out of Figure 4; a user's own method is in it
    for name in ("autosafe-linear", "my-method"):
        run = tmp_path / "runs" / "cartpole" / name
        run.mkdir(parents=True)
        (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    publish_task("cartpole", tmp_path / "runs", docs)
    assert (docs / "cartpole" / "autosafe-linear" / "metrics.jsonl").exists()
    assert methods_with_results(docs / "cartpole") == ["autosafe", "my-method"]
    table = summary_kind(docs / "cartpole")
    assert "T linear schedule" not in table and "my-method" in table


def write_group(root, method, first, seeds, chunks=2, done=True, gamma=0.99):
    """A fake run directory of one seed group: seeds first..first+seeds-1, seed_index from 0."""
    run = root / "quadrotor" / method
    run.mkdir(parents=True)
    config = {"task": "quadrotor", "method": method, "seed": first, "seeds": seeds}
    (run / "config.json").write_text(json.dumps(config | {"gamma": gamma, "chunk_steps": 1000}))
    rows = [
        {"chunk": c, "seed": first + i, "seed_index": i, "step": 1000 * (c + 1)}
        | {"eval_return": 100.0 * (first + i) + c, "train_violations": first + i}
        | {"lam_mean": 0.0, "T_mean": 0.0}
        for c in range(chunks)
        for i in range(seeds)
    ]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    if done:
        record = {"compile_s": 1.0, "mean_chunk_s": 2.0 * seeds, "devices": 2}
        (run / "done.json").write_text(json.dumps(record | {"seed_steps_per_s": 500.0}))


def test_publish_merges_seed_groups_into_one_run_per_method(tmp_path, capsys):
    from experiments.publish import main, summarise

    for first, seeds in ((0, 2), (2, 2), (4, 1)):
        write_group(tmp_path / f"seed{first}", "autosafe", first, seeds)
    write_group(tmp_path / "seed4", "sac", 4, 1, done=False)
    roots = [a for f in (0, 2, 4) for a in ("--runs", str(tmp_path / f"seed{f}"))]
    docs = tmp_path / "docs"
    args = ["--task", "quadrotor", "--to", str(docs), "--no-figure"]
    assert main(args + roots) == 0
    merged = docs / "quadrotor" / "autosafe"
    n = summarise(merged)
    assert n["seeds"] == 5 and n["finished"]
    assert n["final_returns"] == [1.0, 101.0, 201.0, 301.0, 401.0]
    assert n["violations_per_seed"] == [0, 1, 2, 3, 4]
    config = json.loads((merged / "config.json").read_text())
    assert (config["seed"], config["seeds"], config["seed_groups"]) == (
        0,
        5,
        [[0, 2], [2, 2], [4, 1]],
    )
    done = json.loads((merged / "done.json").read_text())
    # 5 seeds x 1000 steps per chunk over 4 + 4 + 2 s of chunks
    assert done["seed_steps_per_s"] == 500.0 and len(done["groups"]) == 3
    assert not summarise(docs / "quadrotor" / "sac")["finished"]

    # an unfinished group leaves the merged run unfinished, and an old done.json goes
    (tmp_path / "seed2" / "quadrotor" / "autosafe" / "done.json").unlink()
    assert main(args + roots) == 0
    assert not (merged / "done.json").exists()


def test_the_timing_table_names_the_cpu_of_each_seed_group(tmp_path, capsys):
    """Merged seed groups that trained on two hosts (one too old to record it) show each host
    with its seeds; a run on one host shows that host alone."""
    from experiments.publish import main, timing_kind

    hosts = {0: None, 2: "aaaa11112222", 4: "aaaa11112222"}
    for first, seeds in ((0, 2), (2, 2), (4, 1)):
        write_group(tmp_path / f"seed{first}", "autosafe", first, seeds)
        write_group(tmp_path / f"seed{first}", "sac", first, seeds)
        for method in ("autosafe", "sac"):
            path = tmp_path / f"seed{first}" / "quadrotor" / method / "done.json"
            record = json.loads(path.read_text())
            host = hosts[first] if method == "autosafe" else "bbbb33334444"
            if host:
                path.write_text(json.dumps(record | {"cpu": "AMD EPYC", "host": host}))
    roots = [a for f in (0, 2, 4) for a in ("--runs", str(tmp_path / f"seed{f}"))]
    docs = tmp_path / "docs"
    assert main(["--task", "quadrotor", "--to", str(docs), "--no-figure", *roots]) == 0
    rows = {line.split(" | ")[0]: line for line in timing_kind(docs / "quadrotor").splitlines()}
    assert rows["| AutoSafe"].endswith(
        "| not recorded (seeds 0-1); AMD EPYC aaaa11112222 (seeds 2-3, 4) |"
    )
    assert rows["| SAC"].endswith("| AMD EPYC bbbb33334444 |")


def test_publish_only_one_run_leaves_the_others_groups_where_they_are(tmp_path, capsys):
    """The quadrotor's AutoSafe has all its groups while SAC has seed 4 only: ``--only
    autosafe`` merges AutoSafe and publishes no one-seed SAC; an unknown run is named."""
    from experiments.publish import main

    for first, seeds in ((0, 2), (2, 2), (4, 1)):
        write_group(tmp_path / f"seed{first}", "autosafe", first, seeds)
    write_group(tmp_path / "seed4", "sac", 4, 1)
    roots = [a for f in (0, 2, 4) for a in ("--runs", str(tmp_path / f"seed{f}"))]
    docs = tmp_path / "docs"
    args = ["--task", "quadrotor", "--to", str(docs), "--no-figure", *roots]
    assert main([*args, "--only", "autosafe"]) == 0
    assert sorted(p.name for p in (docs / "quadrotor").iterdir()) == ["autosafe"]
    capsys.readouterr()
    with pytest.raises(
        SystemExit, match=r"--only simplex: no such run .* \(found: autosafe, sac\)"
    ):
        main([*args, "--only", "simplex"])


@pytest.mark.parametrize(
    "second, message",
    [
        ((1, 2, 0.99), "overlap or leave a gap"),
        ((3, 2, 0.99), "overlap or leave a gap"),
        ((2, 2, 0.995), "config differs in ['gamma']"),
    ],
)
def test_seed_groups_that_do_not_fit_are_refused_by_name(tmp_path, capsys, second, message):
    from experiments.publish import main

    write_group(tmp_path / "a", "autosafe", 0, 2)
    first, seeds, gamma = second
    write_group(tmp_path / "b", "autosafe", first, seeds, gamma=gamma)
    argv = ["--task", "quadrotor", "--to", str(tmp_path / "docs"), "--no-figure"]
    assert main(argv + ["--runs", str(tmp_path / "a"), "--runs", str(tmp_path / "b")]) == 1
    error = capsys.readouterr().err.strip()
    assert error.startswith("error: ") and message in error and len(error.splitlines()) == 1
    assert not (tmp_path / "docs" / "quadrotor").exists()


def test_a_field_an_older_group_lacks_counts_as_its_default(tmp_path, capsys):
    """A group written before ``matmul_dtype`` existed merges with float32 groups (the default
    it trained with), and is refused beside a bfloat16 one, naming the field."""
    from experiments.publish import main

    write_group(tmp_path / "a", "sac", 0, 2)
    write_group(tmp_path / "b", "sac", 2, 3)
    config = tmp_path / "a" / "quadrotor" / "sac" / "config.json"
    argv = ["--task", "quadrotor", "--to", str(tmp_path / "docs"), "--no-figure"]
    argv += ["--runs", str(tmp_path / "a"), "--runs", str(tmp_path / "b")]
    for dtype, code in (("float32", 0), ("bfloat16", 1)):
        config.write_text(json.dumps(json.loads(config.read_text()) | {"matmul_dtype": dtype}))
        assert main(argv) == code
    assert "config differs in ['matmul_dtype']" in capsys.readouterr().err


def test_intervention_table_gives_the_safe_controllers_share_over_training(tmp_path):
    from experiments.publish import intervention_kind, share_text

    """A share per method at five points of training; a run of another length (Simplex's 4
    chunks, as an unfinished group has) names its own chunks' steps beside its shares."""
    root = tmp_path / "cartpole"
    runs = (("autosafe", 0.5, 0.4, 8), ("simplex", 0.2, 0.0, 4), ("sac", 0.0, 0.0, 8))
    for method, share, lam, chunks in runs:
        run = root / method
        run.mkdir(parents=True)
        rows = [
            {"chunk": c, "seed": s, "seed_index": s, "step": 1000 * (c + 1)}
            | {"eval_return": 1.0, "train_violations": 0, "T_mean": 1.0}
            | {"intervention_rate": share / (c + 1) * (s + 1), "lam_mean": lam / (c + 1)}
            for c in range(chunks)
            for s in range(2)
        ]
        (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        (run / "done.json").write_text("{}")
    table = intervention_kind(root)
    assert "1e3 / 3e3 / 5e3 / 7e3 / 8e3 steps" in table  # chunks 0, 2, 4, 6 and 7 of 8
    # AutoSafe's share 0.5 / (c + 1) x (1 + 2) / 2 per seed mean: 75 % at chunk 0, 25 % at chunk 2
    # and the seeds' own: 0.5 / (c + 1) and twice that, 50 and 100 % at chunk 0
    autosafe = "75.0 % (50–100) / 25.0 % (17–33) / 15.0 % (10–20) / 10.7 % (7–14) / 9.4 % (6–12)"
    assert f"| AutoSafe | {autosafe} | 0.40 / 0.05 |" in table
    own = "(chunks ending at 1e3 / 2e3 / 3e3 / 4e3 / 4e3 steps)"
    simplex = "30.0 % (20–40) / 15.0 % (10–20) / 10.0 % (7–13) / 7.5 % (5–10) / 7.5 % (5–10)"
    assert f"| Simplex | {simplex} {own} | — |" in table
    assert "SAC" not in table  # its safe controller never took charge
    assert share_text(np.array([0.001, 0.004])) == "0.2 %"  # seeds that agree: no range
    (root / "autosafe" / "metrics.jsonl").unlink()
    (root / "simplex" / "metrics.jsonl").unlink()
    with pytest.raises(ValueError, match="no method under .* records a safe controller"):
        intervention_kind(root)
