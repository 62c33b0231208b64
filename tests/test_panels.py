"""The plan of the paper-budget seed groups: every group is a valid sweep, each run's groups hold
seeds 0-4 exactly once, and training skips, resumes and keeps groups by what is on disk."""

import json
import sys
from pathlib import Path

import pytest

from autosafe_jax import host
from experiments import panels
from experiments import sweep as sweep_module
from experiments.panels import PLAN, Group, group_root, group_state, run_names

FIGURE4 = ("autosafe", "sac", "simplex", "adalam", "residual", "lyapunov", "lagrangian")


def seeds_by_run(plan: list[Group]) -> dict[tuple[str, str], list[int]]:
    """The seeds of each paper-configuration run of ``plan`` (variants left out)."""
    found: dict[tuple[str, str], list[int]] = {}
    for group in plan:
        if group.variant:
            continue
        for name in run_names(group):
            found.setdefault((group.task, name), []).extend(
                range(group.first, group.first + group.seeds)
            )
    return found


def test_every_run_of_the_plan_gets_seeds_0_to_4_once_from_valid_sweeps():
    found = seeds_by_run(PLAN)  # run_names parses every group's sweep arguments
    assert all(sorted(seeds) == [0, 1, 2, 3, 4] for seeds in found.values()), found
    for task in ("quadrotor", "quadruped"):
        assert {m for t, m in found if t == task} >= set(FIGURE4)
    goals = {m for t, m in found if t == "cartpole" and "@x_goal=" in m}
    assert goals == {f"{m}@x_goal={g}" for m in ("autosafe", "simplex") for g in (0.0, 0.2, 0.3)}
    # issue 14's order: the quadrotor's AutoSafe, SAC and Simplex come first
    first = [g for g in PLAN if g.task in ("quadrotor", "quadruped")][:8]
    assert {g.task for g in first} == {"quadrotor"}
    assert {m for g in first for m in g.methods} == {"autosafe", "sac", "simplex", "residual"}


def test_a_group_trains_two_runs_at_most_and_writes_under_its_first_seed():
    long = [g for g in PLAN if g.task in ("quadrotor", "quadruped") and not g.variant]
    assert all(len(g.methods) * g.seeds <= 2 for g in long)
    # the short no-warm-up variant (5 x 10^5) trains fewer seed-steps than a long group
    assert panels.group_left(panels.NO_WARMUP, Path("out"), Path("kept")) < 2 * 500_000
    group = Group("cartpole", ("autosafe",), 5, 0, ("x_goal=0.2",))
    argv = group.argv(Path("out"))
    assert argv[argv.index("--out") + 1] == str(Path("out") / "seed0")
    assert run_names(group) == ["autosafe@x_goal=0.2"]


def test_the_quadrotor_schedules_come_last_with_their_seed_4_in_one_program():
    """E.2 on the quadrotor trains after every Figure 4 and ablation group, so it holds none
    back; its two schedules' seed 4 share a two-run program."""
    schedules = panels.quadrotor_schedule_groups()
    assert PLAN[-len(schedules) :] == schedules
    assert {m for g in schedules for m in g.methods} == {"autosafe-linear", "autosafe-exp"}
    (shared,) = [g for g in schedules if g.first == 4]
    assert shared.methods == ("autosafe-linear", "autosafe-exp") and shared.devices is None


def test_the_no_warmup_variant_trains_apart_and_is_not_merged(tmp_path):
    """Issue 14's quadruped AutoSafe without the warm-up: five seeds of 10^5 steps in a root of
    its own, so its ``autosafe`` runs never meet the Figure 4 ones, and no merge command."""
    variant = panels.NO_WARMUP
    assert variant in PLAN and PLAN.index(variant) > PLAN.index(
        panels.with_products(Group("quadruped", ("autosafe",), 2, 2))
    )
    (config,) = panels.group_configs(variant)
    assert (config.task, config.method, config.seeds, config.seed) == (
        "quadruped",
        "autosafe",
        5,
        0,
    )
    assert config.warmup_steps == 0 and config.total_steps == 100_000
    (paper,) = panels.group_configs(Group("quadruped", ("autosafe",), 2, 0))
    assert paper.warmup_steps == 1000 and paper.total_steps == 500_000
    out, kept = tmp_path / "out", tmp_path / "kept"
    assert group_root(out, variant) == out / "seed0-no-warmup"
    assert "[no-warmup]" in variant.label()
    paper_group = Group("quadruped", ("autosafe",), 2, 0)
    finish(out, variant)
    panels.keep(variant, out, kept)
    assert group_state(variant, out, kept) == "kept"
    assert group_state(paper_group, out, kept) == "new"  # the Figure 4 group is not touched
    assert panels.publish_commands([variant], out, kept) == []


def finish(root: Path, group: Group, done: bool = True) -> None:
    """Fake the group's sweep: each run writes a config, one metric row and maybe done.json."""
    for name in run_names(group):
        run = group_root(root, group) / group.task / name
        run.mkdir(parents=True, exist_ok=True)
        config = {"task": group.task, "seed": group.first, "seeds": group.seeds}
        (run / "config.json").write_text(json.dumps(config))
        rows = [
            {"chunk": 0, "seed": group.first + i, "seed_index": i, "step": 10}
            for i in range(group.seeds)
        ]
        (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        if done:
            (run / "done.json").write_text(json.dumps({"seed_steps_per_s": 100.0}))


GROUPS = [Group("quadrotor", ("autosafe",), 2, 0), Group("quadrotor", ("autosafe", "sac"), 1, 2)]


def ended_process(sweep):
    """A ``subprocess.Popen`` stand-in: ``sweep(cmd)`` runs at once (faking a sweep's files)
    and gives the exit code that the process's ``wait`` returns."""

    class Ended:
        def __init__(self, cmd: list[str]):
            self.args, self.code = cmd, sweep(cmd)

        def wait(self) -> int:
            return self.code

    return Ended


def test_training_skips_kept_groups_runs_the_rest_and_keeps_each(tmp_path, monkeypatch):
    out, kept = tmp_path / "out", tmp_path / "kept"
    calls = []

    def sweep(cmd):
        calls.append(cmd)
        first = int(cmd[cmd.index("--seed") + 1])
        finish(out, next(g for g in GROUPS if g.first == first))
        return 0

    monkeypatch.setattr(sweep_module.subprocess, "Popen", ended_process(sweep))
    finish(out, GROUPS[0])  # finished earlier, never kept: kept now, not trained again
    assert [group_state(g, out, kept) for g in GROUPS] == ["finished", "new"]
    assert panels.train(GROUPS, out, kept) == 0
    assert len(calls) == 1 and calls[0][-len(GROUPS[1].argv(out)) :] == GROUPS[1].argv(out)
    assert (kept / "seed2" / "quadrotor" / "sac" / "done.json").exists()
    # a new machine: --out is empty, and the kept copies say both groups are done
    new_out = tmp_path / "new"
    assert [group_state(g, new_out, kept) for g in GROUPS] == ["kept", "kept"]
    assert panels.train(GROUPS, new_out, kept) == 0 and len(calls) == 1
    commands = panels.publish_commands(GROUPS, new_out, kept)
    publish = "python -m experiments.publish --task quadrotor"
    both = f"--runs {kept / 'seed0'} --runs {kept / 'seed2'}"
    assert f"quadrotor/autosafe: {publish} {both} --only autosafe" in commands
    assert f"quadrotor/sac: {publish} --runs {kept / 'seed2'} --only sac" in commands


def test_a_failing_sweep_stops_the_plan_with_its_code(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(sweep_module.subprocess, "Popen", ended_process(lambda cmd: 3))
    assert panels.train(GROUPS, tmp_path / "out", tmp_path / "kept") == 3
    assert "exited with 3; run again to resume" in capsys.readouterr().err
    assert not (tmp_path / "kept").exists()


def test_keep_only_copies_a_started_group_with_its_curve_and_no_done(tmp_path):
    out, kept = tmp_path / "out", tmp_path / "kept"
    finish(out, GROUPS[0], done=False)
    assert group_state(GROUPS[0], out, kept) == "started"
    assert panels.keep_started(GROUPS, out, kept) == [GROUPS[0]]
    copy = kept / "seed0" / "quadrotor" / "autosafe"
    assert (copy / "metrics.jsonl").exists() and not (copy / "done.json").exists()
    assert group_state(GROUPS[0], tmp_path / "new", kept) == "new"  # kept unfinished: train it
    assert "started at step 10" in panels.listing(GROUPS, out, kept)


@pytest.mark.parametrize("argv", [["--list"], ["--keep-only"]])
def test_the_cli_needs_out(argv, capsys):
    with pytest.raises(SystemExit):
        panels.main(argv)
    assert "--out" in capsys.readouterr().err


def test_the_listing_projects_the_hours_left_from_the_kept_groups_rate(tmp_path):
    out, kept = tmp_path / "out", tmp_path / "kept"
    assert panels.projection(GROUPS, out, kept) == [
        "quadrotor: 4e+06 seed-steps left (no kept group gives a rate yet)"
    ]
    finish(out, GROUPS[0])
    panels.keep(GROUPS[0], out, kept)
    finish(out, GROUPS[1], done=False)  # two runs of one seed at step 10 of 10^6
    left = 2 * (1_000_000 - 10)
    assert panels.group_left(GROUPS[1], out, kept) == left
    at = f"about {left / 100 / 3600:.1f} h at 100 seed-steps/s"
    assert panels.projection(GROUPS, out, kept) == [
        f"quadrotor: {left:.3g} seed-steps left, {at} (the mean of its kept groups' median "
        f"chunks; {left / 100 / 3600:.1f} h at 100, their sittings' rate)"
    ]
    done = group_root(kept, GROUPS[0]) / "quadrotor" / "autosafe" / "done.json"
    done.write_text(json.dumps({"seed_steps_per_s": 80.0, "median_seed_steps_per_s": 100.0}))
    assert (
        f"; {left / 80 / 3600:.1f} h at 80, their sittings' rate)"
        in panels.projection(GROUPS, out, kept)[0]
    )


def test_kept_rate_is_the_median_chunks_rate_where_done_json_gives_one(tmp_path):
    """A group trained beside other work has a few slow chunks that pull its mean rate down:
    the plan reads the rate at the median chunk, and the mean rate of a done.json without it."""
    out, kept = tmp_path / "out", tmp_path / "kept"
    for group in GROUPS:
        finish(out, group)
        panels.keep(group, out, kept)
    median = {"seed_steps_per_s": 100.0, "median_seed_steps_per_s": 160.0}
    done = group_root(kept, GROUPS[0]) / "quadrotor" / "autosafe" / "done.json"
    done.write_text(json.dumps(median))
    # the first group's run at 160 (its median), the second's two runs at 100 (their mean)
    assert panels.kept_rates(GROUPS, kept) == {"quadrotor": pytest.approx(120.0)}
    # over the sittings, slow chunks included: all three at 100
    assert panels.kept_rates(GROUPS, kept, median=False) == {"quadrotor": pytest.approx(100.0)}


def test_within_trains_only_the_groups_that_finish_in_time_and_says_why_not(
    tmp_path, monkeypatch, capsys
):
    """At the kept group's sittings' rate (100 seed-steps/s, 10 % margin), a new group of
    2 x 10^6 seed-steps needs 6.1 h: with 5 h left it waits, and a later one half trained
    (3.1 h) is trained; a task without a kept group never fits; a non-positive --within is
    refused by name."""
    out, kept = tmp_path / "out", tmp_path / "kept"
    finish(out, GROUPS[0])
    panels.keep(GROUPS[0], out, kept)  # gives the quadrotor its rate: 100 seed-steps/s
    # over its sittings; its median chunk ran faster, which --within does not count on
    done = group_root(kept, GROUPS[0]) / "quadrotor" / "autosafe" / "done.json"
    done.write_text(json.dumps({"seed_steps_per_s": 100.0, "median_seed_steps_per_s": 200.0}))
    big, half = Group("quadrotor", ("sac",), 2, 0), Group("quadrotor", ("simplex",), 2, 0)
    finish(out, half, done=False)
    rows = [{"chunk": 49, "seed": i, "seed_index": i, "step": 500_000} for i in (0, 1)]
    metrics = group_root(out, half) / "quadrotor" / "simplex" / "metrics.jsonl"
    metrics.write_text("".join(json.dumps(r) + "\n" for r in rows))
    cartpole = Group("cartpole", ("simplex",), 5, 0)
    plan = [GROUPS[0], big, cartpole, half]
    trained = []

    def sweep(argv):
        task, method = argv[argv.index("--task") + 1], argv[argv.index("--methods") + 1]
        trained.append(f"{task}/{method}")
        finish(out, next(g for g in plan if (g.task, g.methods[0]) == (task, method)))
        return 0

    monkeypatch.setattr(sweep_module, "run_in_process", sweep)
    assert panels.train(plan, out, kept, within_s=5 * 3600.0, clock=lambda: 0.0) == 0
    assert trained == ["quadrotor/simplex"] and group_state(half, out, kept) == "kept"
    said = capsys.readouterr().out
    assert (
        "left for later: quadrotor sac seeds 0-1 needs about 6.1 h at 100 seed-steps/s, 5.0 h"
        in said
    )
    assert "left for later: cartpole simplex seeds 0-4 (no kept cartpole group gives" in said
    with pytest.raises(SystemExit):
        panels.main(["--out", str(out), "--within", "0"])
    assert "--within 0.0: expected a positive number of hours" in capsys.readouterr().err


def products_by_run(plan: list[Group]) -> dict[tuple[str, str, str], set[str]]:
    """The ``matmul_dtype`` of each (variant, task, method) over ``plan``'s groups."""
    dtypes: dict[tuple[str, str, str], set[str]] = {}
    for group in plan:
        for config in panels.group_configs(group):
            key = (group.variant, group.task, config.method)
            dtypes.setdefault(key, set()).add(config.matmul_dtype)
    return dtypes


def test_on_a_fast_bfloat16_cpu_the_unstarted_quadrotor_and_quadruped_runs_take_bfloat16(
    tmp_path,
):
    """Every group of a (task, run) trains with the same products; the quadrotor's AutoSafe
    and SAC (begun in float32), the cart-pole and glucose ablations and the quadrotor's T
    schedules (compared with its float32 AutoSafe) stay float32; the other quadrotor and
    quadruped runs, the no-warm-up variant included, train in bfloat16."""
    plan = panels.for_this_machine(PLAN, tmp_path / "out", tmp_path / "kept", fast=True)
    dtypes = products_by_run(plan)
    assert all(len(found) == 1 for found in dtypes.values()), dtypes
    for (variant, task, method), (dtype,) in dtypes.items():
        float32 = task in ("cartpole", "glucose") or (task, method) in panels.FLOAT32_STARTED
        float32 = float32 or method in ("autosafe-linear", "autosafe-exp")
        assert dtype == ("float32" if float32 else "bfloat16"), (variant, task, method)
    assert ("", "quadrotor", "simplex") in dtypes and (
        "no-warmup",
        "quadruped",
        "autosafe",
    ) in dtypes
    assert "bfloat16" in panels.NO_WARMUP.label()
    float32 = panels.in_float32(panels.NO_WARMUP)
    assert "bfloat16" not in float32.label() and "matmul_dtype" not in " ".join(float32.options)
    assert float32.options and panels.in_float32(float32) == float32
    assert plan == PLAN  # nothing has started: PLAN is the plan of such a CPU


def test_elsewhere_unstarted_runs_take_float32_and_started_ones_keep_their_precision(tmp_path):
    """On a CPU without native bfloat16 the unstarted runs train in float32, but a method with
    a finished kept run or a run started under ``--out`` keeps that run's precision in all its
    groups (the seed-4 pair included); a kept unfinished run fixes nothing."""
    out, kept = tmp_path / "out", tmp_path / "kept"
    assert products_by_run(panels.for_this_machine(PLAN, out, kept, fast=False)) == {
        key: {"float32"} for key in products_by_run(PLAN)
    }
    simplex, adalam, lyapunov = (
        next(g for g in PLAN if g.task == "quadrotor" and g.methods == (m,))
        for m in ("simplex", "adalam", "lyapunov")
    )
    for root, group, done in ((kept, simplex, True), (out, adalam, False), (kept, lyapunov, False)):
        finish(root, group, done=done)
        (run,) = run_names(group)
        config = group_root(root, group) / group.task / run / "config.json"
        config.write_text(json.dumps({"matmul_dtype": "bfloat16"}))
    dtypes = products_by_run(panels.for_this_machine(PLAN, out, kept, fast=False))
    assert dtypes[("", "quadrotor", "simplex")] == {"bfloat16"}
    assert dtypes[("", "quadrotor", "residual")] == {"bfloat16"}  # its seed 4 is Simplex's pair
    assert dtypes[("", "quadrotor", "adalam")] == {"bfloat16"}
    assert dtypes[("", "quadrotor", "lyapunov")] == {"float32"}
    assert dtypes[("", "quadruped", "simplex")] == {"float32"}
    assert "bfloat16" not in panels.for_this_machine([lyapunov], out, kept, False)[0].label()
    (no_warmup,) = panels.for_this_machine([panels.NO_WARMUP], out, kept, fast=False)
    assert no_warmup.options == ("--warmup-steps", "0", "--steps", "100000")


def test_two_started_precisions_in_one_group_are_refused(tmp_path):
    out, kept = tmp_path / "out", tmp_path / "kept"
    pair = next(g for g in PLAN if g.task == "quadrotor" and g.methods == ("simplex", "residual"))
    finish(out, pair, done=False)
    for name, dtype in zip(run_names(pair), ("bfloat16", "float32"), strict=True):
        config = group_root(out, pair) / pair.task / name / "config.json"
        config.write_text(json.dumps({"matmul_dtype": dtype}))
    with pytest.raises(ValueError, match=r"different products \['bfloat16', 'float32'\]"):
        panels.for_this_machine(PLAN, out, kept, fast=True)


def test_only_avx512_bf16_or_amx_bf16_make_bfloat16_fast():
    from autosafe_jax.host import fast_bfloat16

    assert fast_bfloat16(["avx2", "fma", "avx512f", "avx512_bf16"])
    assert fast_bfloat16(["avx2", "amx_tile", "amx_bf16"])
    assert not fast_bfloat16(["avx2", "fma", "avx512f", "avx512_vnni"])
    assert not fast_bfloat16([])


def test_every_one_run_group_trains_on_one_device_and_all_but_the_last_have_a_partner():
    """A method without a partner leaves seed 4 as a group of one run: it trains on one device
    (``--devices 1``), and the plan pairs each such group with the next one."""
    single = [g for g in PLAN if g.runs == 1]
    assert single and all(g.devices == 1 for g in single)
    assert all(g.devices is None for g in PLAN if g.runs > 1)
    argv = single[0].argv(Path("out"))
    assert argv[argv.index("--devices") + 1] == "1" and "1-device" in single[0].label()
    assert "--devices" not in GROUPS[0].argv(Path("out"))
    out, kept = Path("out-that-does-not-exist"), Path("kept-that-does-not-exist")
    partners = [panels.partner(PLAN, g, out, kept) for g in single]
    assert partners[:-1] == single[1:] and partners[-1] is None
    assert panels.partner(PLAN, GROUPS[0], out, kept) is None


ALONE = [
    Group("quadrotor", ("adalam",), 1, 4, devices=1),
    Group("quadrotor", ("autosafe",), 2, 0),
    Group("quadruped", ("lyapunov",), 1, 4, devices=1),
]


class FakeSweeps:
    """``start_in_process``/``run_in_process`` stand-ins: a sweep ends (faking its runs' files
    under ``out``) only once every sweep started before the first wait has been started."""

    def __init__(self, out: Path, plan: list[Group], codes: dict[str, int] | None = None):
        self.out, self.plan, self.codes = out, plan, codes or {}
        self.events: list[str] = []

    def name(self, argv: list[str]) -> str:
        return f"{argv[argv.index('--task') + 1]}/{argv[argv.index('--methods') + 1]}"

    def finish(self, argv: list[str]) -> int:
        name = self.name(argv)
        code = self.codes.get(name, 0)
        if not code:
            finish(self.out, next(g for g in self.plan if g.argv(self.out) == argv))
        return code

    def start(self, argv: list[str]):
        if "--cpus" in argv:  # the share of the cores it was pinned to; the group's own argv
            at = argv.index("--cpus")
            self.events.append(f"start {self.name(argv)} on {argv[at + 1]}")
            argv = argv[:at] + argv[at + 2 :]
        else:
            self.events.append(f"start {self.name(argv)}")
        fake = self

        class Proc:
            args = [sys.executable, "-m", "experiments.sweep", *argv]

            def poll(self):
                return fake.finish(argv)

        return Proc()

    def wait(self, proc) -> int:
        argv = proc.args[3:]
        self.events.append(f"end {self.name(argv)}")
        return self.codes.get(self.name(argv), 0)

    def run(self, argv: list[str]) -> int:
        self.events.append(f"alone {self.name(argv)}")
        return self.finish(argv)


def test_one_device_groups_train_side_by_side_and_each_is_kept_when_it_ends(tmp_path, monkeypatch):
    out, kept = tmp_path / "out", tmp_path / "kept"
    fake = FakeSweeps(out, ALONE)
    for name in ("start_in_process", "wait_in_process", "run_in_process"):
        monkeypatch.setattr(sweep_module, name, getattr(fake, name.split("_")[0]))
    monkeypatch.setattr(host, "split_cpus", lambda parts: ["0,1", "2,3"][:parts])
    assert panels.train(ALONE, out, kept) == 0
    # the quadruped's seed 4 is pulled forward beside the quadrotor's, each sweep on its own
    # cores; the 2-run group after, unpinned
    assert fake.events == [
        "start quadrotor/adalam on 0,1",
        "start quadruped/lyapunov on 2,3",
        "end quadrotor/adalam",
        "end quadruped/lyapunov",
        "alone quadrotor/autosafe",
    ]
    assert [group_state(g, out, kept) for g in ALONE] == ["kept"] * 3


def test_a_failing_sweep_beside_another_ends_the_plan_after_the_other_is_kept(
    tmp_path, monkeypatch
):
    out, kept = tmp_path / "out", tmp_path / "kept"
    fake = FakeSweeps(out, ALONE, codes={"quadrotor/adalam": 5})
    for name in ("start_in_process", "wait_in_process", "run_in_process"):
        monkeypatch.setattr(sweep_module, name, getattr(fake, name.split("_")[0]))
    assert panels.train(ALONE, out, kept) == 5
    assert [group_state(g, out, kept) for g in ALONE] == ["new", "new", "kept"]
    assert "alone quadrotor/autosafe" not in fake.events


def test_a_sweep_started_beside_another_names_its_command_when_it_fails(capsys):
    class Ended:
        """What ``wait_in_process`` reads of a process: its command and its exit code."""

        args = [sys.executable, "-m", "experiments.sweep", *ALONE[0].argv(Path("out"))]

        def wait(self) -> int:
            return 5

    assert sweep_module.wait_in_process(Ended()) == 5
    line = capsys.readouterr().err.strip()
    assert line.startswith("error: python -m experiments.sweep --task quadrotor --methods adalam")
    assert line.endswith("exited with 5; run again to resume")


def test_a_one_run_group_needs_half_the_rate_and_a_pair_that_does_not_fit_goes_alone(
    tmp_path, monkeypatch, capsys
):
    """At the quadrotor's kept rate of 100 seed-steps/s, a one-run group of 10^6 steps trains
    at 50: 6.1 h with the margin. The quadruped has no rate, so the pair does not fit and the
    quadrotor's group is tried alone; one-run groups do not enter the kept rate."""
    out, kept = tmp_path / "out", tmp_path / "kept"
    finish(out, GROUPS[0])
    panels.keep(GROUPS[0], out, kept)  # 100 seed-steps/s
    solo = Group("quadrotor", ("adalam",), 1, 0, devices=1)
    finish(out, solo)
    panels.keep(solo, out, kept)
    done = group_root(kept, solo) / "quadrotor" / "adalam" / "done.json"
    done.write_text(json.dumps({"seed_steps_per_s": 10.0}))
    plan = [GROUPS[0], solo, *ALONE]
    assert panels.kept_rates(plan, kept) == {"quadrotor": pytest.approx(100.0)}
    assert panels.group_rate(ALONE[0], plan, kept) == pytest.approx(50.0)
    fake = FakeSweeps(out, plan)
    for name in ("start_in_process", "wait_in_process", "run_in_process"):
        monkeypatch.setattr(sweep_module, name, getattr(fake, name.split("_")[0]))
    assert panels.train(plan, out, kept, within_s=6 * 3600.0, clock=lambda: 0.0) == 0
    said = capsys.readouterr().out
    assert "left for later: quadrotor adalam seeds 4-4 1-device beside quadruped" not in said
    assert "quadrotor adalam seeds 4-4 1-device needs about 6.1 h at 50 seed-steps/s" in said
    assert panels.train(plan, out, kept, within_s=6.2 * 3600.0, clock=lambda: 0.0) == 0
    assert fake.events[0] == "alone quadrotor/adalam"
