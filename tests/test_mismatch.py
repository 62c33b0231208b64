"""Issue 21's measurements on plants the model got wrong: the safe controller alone over the
declared range (``experiments.mismatch``) and the table and figure of the runs trained on a
mismatched plant (``experiments.publish``'s ``mismatch`` and ``safe-controller`` kinds)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments import mismatch, publish


def test_envelope_starts_touch_every_row_and_lie_in_the_envelope():
    from lmi.envelope import load_envelope

    envelope = load_envelope("cartpole")
    starts = mismatch.envelope_starts(envelope, 40, seed=1).astype(float)
    risk = np.einsum("ki,ij,kj->k", starts, envelope.P, starts)
    rows = np.asarray(envelope.state_rows)
    assert risk.max() == pytest.approx(1.0, abs=1e-5)
    # the first len(rows) starts are the touching points: each reaches its own row's maximum
    reach = np.einsum("ki,ki->k", rows, starts[: len(rows)])
    best = np.sqrt(np.einsum("ki,ij,kj->k", rows, envelope.Q, rows))
    np.testing.assert_allclose(reach, best, rtol=1e-5)
    assert (risk[len(rows) + (40 - len(rows)) // 2 :] < 1.0).all()  # the interior half
    with pytest.raises(ValueError, match="count is 3; expected more than the 8 state rows"):
        mismatch.envelope_starts(envelope, 3, seed=0)


def test_the_safe_controller_measure_over_the_cartpole_range(tmp_path, capsys):
    """Cart-pole, 12 starts on each of the 16 corners: the robust envelope never leaves itself
    (its certificate covers the corners), the nominal one leaves its envelope at some corner
    (its decrease condition is tight at the nominal model) without a violation; the JSON and its
    table say so."""
    out = tmp_path / "mismatch" / "safe_controller.json"
    argv = ["--tasks", "cartpole", "--starts", "12", "--draws", "0", "--out", str(out)]
    assert mismatch.main(argv) == 0
    result = json.loads(out.read_text())["cartpole"]
    assert result["corners"] == 16 and len(result["robust"]["plants"]) == 16
    assert result["robust"]["largest_risk"] <= 1.0 + 1e-4
    assert result["nominal"]["largest_risk"] > 1.5
    assert result["nominal"]["violating_starts"] == result["robust"]["violating_starts"] == 0
    assert "cartpole   robust  : 0/16 plants violated" in capsys.readouterr().out
    table = publish.safe_controller_kind(out.parent)
    assert "| cartpole | nominal | 0 of 16 (16 corners) | 0 of 192 |" in table


def test_a_negative_draw_count_is_a_one_line_error(capsys):
    with pytest.raises(SystemExit):
        mismatch.main(["--draws", "-1"])
    assert "--draws is -1; expected 0 or more" in capsys.readouterr().err


def write_run(root, name, config, returns, violations):
    """A run directory with ``config.json`` and a metrics file of seeds x chunks values."""
    run = root / name
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"task": "cartpole", **config}))
    rows = [
        {"chunk": c, "seed": s, "seed_index": s, "step": 1000 * (c + 1)}
        | {"eval_return": returns[s][c], "train_violations": violations[s][c]}
        | {"lam_mean": 0.0, "T_mean": 0.0}
        for s in range(len(returns))
        for c in range(len(returns[0]))
    ]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (run / "done.json").write_text("{}")


def test_the_mismatch_table_and_figure_from_published_runs(tmp_path):
    corner = [["cart_mass", 0.7], ["cart_friction", 18.0]]
    runs = tmp_path / "runs" / "cartpole"
    write_run(
        runs,
        "autosafe@cart_mass=0.7",
        dict(method="autosafe", env_overrides=corner),
        [[100, 200], [120, 220]],
        [[0, 0], [0, 0]],
    )
    write_run(
        runs,
        "autosafe@robust@cart_mass=0.7",
        dict(method="autosafe", env_overrides=corner, robust_envelope=True),
        [[90, 190], [110, 210]],
        [[0, 0], [0, 0]],
    )
    write_run(
        runs,
        "sac@cart_mass=0.7",
        dict(method="sac", env_overrides=corner),
        [[10, 20], [30, 40]],
        [[5, 9], [3, 4]],
    )
    write_run(
        runs,
        "autosafe@robust",
        dict(method="autosafe", robust_envelope=True),
        [[300, 400], [320, 420]],
        [[0, 0], [0, 0]],
    )
    results = tmp_path / "results"
    figure4 = results / "cartpole"  # the task's Figure 4 run goes on for a third chunk
    write_run(
        figure4,
        "autosafe",
        dict(method="autosafe"),
        [[1, 500, 9], [1, 600, 9]],
        [[0, 1, 1], [0, 0, 0]],
    )
    argv = ["--task", "cartpole", "--runs", str(tmp_path / "runs")]
    argv += ["--to", str(results / "mismatch"), "--images", str(tmp_path / "images")]
    assert publish.main(argv) == 0
    assert (tmp_path / "images" / "mismatch_cartpole.png").stat().st_size > 0
    lines = publish.mismatch_kind(results / "mismatch" / "cartpole").splitlines()
    assert "eval return after 2e3 steps, 2 seeds" in lines[0]
    body = [line.split(" | ") for line in lines[2:]]
    assert [row[1:3] for row in body] == [
        ["AutoSafe", "nominal"],
        ["AutoSafe", "robust"],
        ["SAC", "none (model-free)"],
        ["AutoSafe", "robust"],
        ["AutoSafe", "nominal (Figure 4 run)"],
    ]
    assert body[0][0] == "| cart_mass=0.7, cart_friction=18"
    assert body[2][3:] == ["30 ± 10", "13 (9, 4) |"]
    assert body[4][0] == "| nominal (the model's)"
    assert body[4][3:] == ["550 ± 50", "1 (1, 0) |"]  # at step 2000, not its last chunk


def test_the_training_plan_trains_on_the_worst_corner_and_every_sweep_accepts_it(tmp_path):
    """Each task's training plant is a corner of its declared range, the one whose
    nominal-envelope closed loops went furthest out (or crashed most) in the committed
    safe_controller.json; every sweep of the plan parses and builds its configs."""
    import envs_mjx
    from envs_mjx.randomise import declared_ranges
    from experiments.sweep import build_parser, parse_methods, sweep_config

    measured = json.loads(mismatch.DEFAULT_OUT.read_text())
    for task, (_, plant) in mismatch.TRAINING.items():
        ranges = declared_ranges(envs_mjx.make(task))
        assert plant.keys() == ranges.keys()
        assert all(plant[k] in ranges[k] for k in ranges), f"{task}: {plant} is not a corner"
        corners = measured[task]["nominal"]["plants"][: measured[task]["corners"]]
        worst = max(corners, key=lambda c: (c["violating_starts"], c["largest_risk"]))
        assert worst["violating_starts"] == next(
            c["violating_starts"] for c in corners if c["plant"] == pytest.approx(plant)
        )
        assert worst["largest_risk"] == pytest.approx(  # the heavy quadrotors tie to 1e-4
            next(c["largest_risk"] for c in corners if c["plant"] == pytest.approx(plant)),
            rel=1e-3,
        )
    commands = mismatch.training_commands(tmp_path, seeds=2)
    assert len(commands) == 9
    for argv in commands:
        args = build_parser().parse_args(argv)
        configs = [sweep_config(args, m) for m in parse_methods(args.methods)]
        assert all(c.seeds == 2 for c in configs)
    robust = [c for c in commands if "robust_envelope=true" in c]
    assert len(robust) == 6 and sum("--env" not in c for c in robust) == 3
