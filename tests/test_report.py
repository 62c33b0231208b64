"""``make report``: the page built from a tiny fixture of results has a section per paper figure or
claim, embeds its figures, shows the fixture's numbers, flips its verdicts when the data do, lists
what is missing and references nothing outside itself."""

import base64
import html
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from experiments.report import build_report, combine_verdicts

ENVELOPES = Path(__file__).resolve().parents[1] / "lmi" / "envelopes"
SECTIONS = (
    "fig4-cartpole",
    "fig4-glucose",
    "fig4-quadrotor",
    "fig4-quadruped",
    "s61",
    "fig5",
    "fig6",
    "s62",
    "e1",
    "e2",
    "e3",
    "e4",
    "e5",
    "e6",
    "missing",
)


def write_run(root: Path, task: str, name: str, **curves: list[list[float]]) -> None:
    """A published run: ``curves`` maps metric names to per-seed lists over 3 chunks of 1000
    steps (``eval_return`` and ``train_violations`` required; the others have defaults)."""
    run_dir = root / task / name
    run_dir.mkdir(parents=True)
    defaults = {
        "critic_loss": [1.0, 0.5, 0.4],
        "actor_loss": [-1.0, -2.0, -3.0],
        "lam_mean": [0.3, 0.1, 0.0],
        "T_mean": [20.0, 22.0, 24.0],
    }
    seeds = len(curves["eval_return"])
    rows = []
    for seed in range(seeds):
        for chunk in range(3):
            row = {"chunk": chunk, "seed": seed, "seed_index": seed, "step": 1000 * (chunk + 1)}
            row.update({k: v[chunk] for k, v in defaults.items()})
            row.update({k: v[seed][chunk] for k, v in curves.items()})
            rows.append(row)
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (run_dir / "config.json").write_text(json.dumps({"task": task, "t_min": 1.0, "t_max": 25.0}))
    (run_dir / "done.json").write_text("{}")


def write_goal_run(root: Path, method: str, goal: float, final: float, **curves) -> None:
    """A cart-pole run of ``method`` with x_goal = ``goal``: 2 seeds whose evaluation ends at
    ``final``, no violations (``curves`` as ``write_run``'s, on top)."""
    write_run(
        root,
        "cartpole",
        f"{method}@x_goal={goal}",
        eval_return=[[1, 2, final]] * 2,
        train_violations=[[0, 0, 0]] * 2,
        **curves,
    )


def fixture_results(root: Path, simplex_wins: bool = False) -> Path:
    """Cart-pole with AutoSafe and Simplex (2 seeds x 3 chunks); glucose and the rest missing.
    ``simplex_wins``: Simplex ends higher with no violation while AutoSafe violates."""
    auto_violations = [[0, 1, 1], [0, 0, 1]] if simplex_wins else [[0, 0, 0], [0, 0, 0]]
    write_run(
        root,
        "cartpole",
        "autosafe",
        eval_return=[[100, 300, 400], [120, 320, 410]],
        train_violations=auto_violations,
        T_mean=[[20, 22, 24], [21, 23, 25]],
    )
    simplex_returns = [[90, 450, 500], [110, 460, 510]]
    if not simplex_wins:
        simplex_returns = [[90, 250, 300], [110, 260, 310]]
    simplex_violations = [[0, 0, 0], [0, 0, 0]] if simplex_wins else [[1, 2, 2], [0, 1, 1]]
    write_run(
        root,
        "cartpole",
        "simplex",
        eval_return=simplex_returns,
        train_violations=simplex_violations,
    )
    return root


def build(results: Path, tmp_path: Path) -> str:
    out = build_report(results, tmp_path / "report.html", ENVELOPES)
    return out.read_text()


def section(page: str, key: str) -> str:
    match = re.search(rf'<section id="{key}"[^>]*>.*?</section>', page, re.S)
    assert match, f"no section {key}"
    return match.group(0)


def verdict(page: str, key: str) -> str:
    return re.search(rf'<section id="{key}" data-verdict="([^"]+)"', page).group(1)


def images(html_text: str) -> list[bytes]:
    return [
        base64.b64decode(m) for m in re.findall(r'src="data:image/png;base64,([^"]+)"', html_text)
    ]


@pytest.fixture(scope="module")
def page(tmp_path_factory) -> str:
    tmp = tmp_path_factory.mktemp("report")
    return build(fixture_results(tmp / "results"), tmp)


def test_every_figure_and_claim_has_a_section(page):
    for key in SECTIONS:
        section(page, key)
    assert verdict(page, "fig4-glucose") == "missing"


def test_figures_present_are_embedded_pngs(page):
    for key in ("fig4-cartpole", "e1", "e4"):
        pngs = images(section(page, key))
        assert pngs and all(p.startswith(b"\x89PNG") for p in pngs), key
    assert not images(section(page, "fig4-glucose"))


def test_numbers_are_the_fixtures(page):
    cartpole = section(page, "fig4-cartpole")
    assert "405 ± 5" in cartpole  # AutoSafe's final returns 400 and 410
    assert "305 ± 5" in cartpole  # Simplex's 300 and 310
    assert "3 (2, 1)" in cartpole  # Simplex's violations: all seeds (per seed)
    assert "24.5 ± 0.5" in section(page, "e4")  # AutoSafe's final T: 24 and 25
    assert "1 of 2" in section(page, "e4")  # one seed ends at the bound 25


def test_verdicts_follow_the_data_both_ways(page, tmp_path):
    assert verdict(page, "fig4-cartpole") == "partly reproduced"  # best, but Simplex not comparable
    assert 'data-verdict="reproduced"><td>AutoSafe has the best' in section(page, "fig4-cartpole")
    flipped = build(fixture_results(tmp_path / "results", simplex_wins=True), tmp_path)
    assert 'data-verdict="contradicted"><td>AutoSafe has the best' in section(
        flipped, "fig4-cartpole"
    )


def test_missing_items_are_listed_with_their_commands(page):
    missing = section(page, "missing")
    assert "Figure 4, glucose" in missing
    assert "make sweep TASK=glucose SEEDS=5" in missing
    assert "--env x_goal=0.2" in missing  # E.6
    assert "E.2 on cart-pole: autosafe-linear, autosafe-exp" in missing


def item(missing: str, what: str) -> str:
    """The text of the missing item that starts with ``what``."""
    match = re.search(rf"<li>{re.escape(html.escape(what))}.*?</li>", missing)
    assert match, what
    return html.unescape(match.group(0))


def test_missing_items_say_what_training_they_need_and_whether_make_panels_plans_it(tmp_path):
    """Seed-steps per item (5 seeds at the paper's budget; the plan's budget for its variant),
    whether ``make panels`` trains them, and hours once a task's kept seed groups give a rate;
    the total counts each run once."""
    results = fixture_results(tmp_path / "results")
    missing = section(build(results, tmp_path), "missing")
    e2 = item(missing, "E.2 on quadrotor: autosafe, autosafe-linear, autosafe-exp")
    assert e2.endswith(
        "(1.5e7 seed-steps, no kept seed group to time it yet; in make panels' plan)</li>"
    )
    assert "(5e6 seed-steps, no kept seed group to time it yet; not in make panels' plan)" in item(
        missing, "Figure 4, cart-pole"
    )
    assert "(2e6 seed-steps, no kept seed group to time it yet; in make panels' plan)" in item(
        missing, "E.6 at x_goal = 0.2: autosafe, simplex"
    )
    assert "(5e5 seed-steps" in item(missing, "the quadruped's AutoSafe without")  # 5 x 1e5
    # The quadruped's AutoSafe is planned, its T schedules are not.
    assert "1 of the 3 runs in make panels' plan)" in item(missing, "E.2 on quadruped")
    # Figure 4's quadrotor runs come back under E.1, E.2, E.4 and E.5 but count once: 7 + 2
    # (E.2) + 2 (E.3) + 1 (CBF) runs of 5 x 1e6.
    total = html.unescape(re.search(r"<p>In all.*?</p>", missing).group(0))
    assert "quadrotor 6e7 (no kept seed group to time it yet)" in total

    # AutoSafe's seeds 0-1 kept under units/: they time the quadrotor and count as trained.
    done = results / "units" / "seed0" / "quadrotor" / "autosafe" / "done.json"
    done.parent.mkdir(parents=True)
    done.write_text(json.dumps({"median_seed_steps_per_s": 1000.0}))
    missing = section(build(results, tmp_path), "missing")
    e2 = item(missing, "E.2 on quadrotor")
    assert "(1.3e7 seed-steps, about 3.6 h; in make panels' plan)" in e2
    assert "quadrotor 1000)" in missing
    # Its sittings ran at half that (slow chunks, pauses): the hours become a range.
    done.write_text(json.dumps({"median_seed_steps_per_s": 1000.0, "seed_steps_per_s": 500.0}))
    missing = section(build(results, tmp_path), "missing")
    assert "(1.3e7 seed-steps, about 3.6–7.2 h; in make" in item(missing, "E.2 on quadrotor")
    assert "median chunks (quadrotor 1000)" in missing
    assert "sittings' rate (quadrotor 500)" in html.unescape(missing)
    # All of AutoSafe's groups kept (its seed 4 shares a program with SAC's): nothing to train.
    for first, method in ((2, "autosafe"), (4, "autosafe"), (4, "sac")):
        done = results / "units" / f"seed{first}" / "quadrotor" / method / "done.json"
        done.parent.mkdir(parents=True)
        done.write_text("{}")
    e4 = item(section(build(results, tmp_path), "missing"), "E.4 on quadrotor: autosafe")
    assert "(all its seed groups are kept under units/: publish merges them; in make" in e4


def test_a_panel_with_autosafe_alone_shows_it_and_waits_for_a_baseline(tmp_path):
    """The quadrotor with only AutoSafe published: its curve and numbers are shown, the claims
    stay missing (nothing to compare with), and the six absent methods are listed."""
    results = fixture_results(tmp_path / "results")
    returns = [[100, 600, 900], [120, 620, 910]]
    write_run(results, "quadrotor", "autosafe", eval_return=returns, train_violations=[[0] * 3] * 2)
    quadrotor = section(build(results, tmp_path), "fig4-quadrotor")
    assert 'data-verdict="missing"' in quadrotor
    assert "budget so far for quadrotor: AutoSafe (under quadrotor/)" in quadrotor
    assert "905 ± 5" in quadrotor and len(images(quadrotor)) == 1
    assert "sac, simplex, adalam, residual, lyapunov, lagrangian" in quadrotor
    assert not images(
        section(build(fixture_results(tmp_path / "empty"), tmp_path), "fig4-quadrotor")
    )


def test_the_bound_explains_the_ramp_only_where_a_seed_ends_at_it(page, tmp_path):
    """Cart-pole's seed 1 ends at T = 25: the bound sets its ramp. A quadrotor run whose T
    touched 25 and fell back gets the note without that reading."""
    assert "There the bound, not the data, sets the ramp" in section(page, "e4")
    results = tmp_path / "results"
    write_run(
        results,
        "quadrotor",
        "autosafe",
        eval_return=[[1, 2, 3]] * 2,
        train_violations=[[0] * 3] * 2,
        T_mean=[[20, 25, 18], [21, 24.9, 17]],
    )
    e4 = section(build(results, tmp_path), "e4")
    assert "quadrotor: T ends at its upper bound 25 on 0 of 2 seeds (2 reached it" in e4
    assert "No seed ends there" in e4 and "the bound, not the data" not in e4


def test_page_references_nothing_outside_itself(page):
    targets = re.findall(r'(?:src|href)\s*=\s*["\']([^"\']*)', page)
    assert targets
    assert all(t.startswith(("#", "data:image/png;base64,")) for t in targets)
    for external in ("<link", "<script", "@import", "url("):
        assert external not in page


def test_goal_runs_drive_section_6_2_figure_5_and_e6(tmp_path):
    results = tmp_path / "results"
    for goal, T in ((0.0, 5.0), (0.3, 20.0)):
        write_goal_run(results, "autosafe", goal, 400, T_mean=[[T, T, T], [T, T, T + 1]])
        write_goal_run(results, "simplex", goal, 100)
    page = build(results, tmp_path)
    assert "fig4-cartpole" in page and verdict(page, "fig4-cartpole") == "missing"
    assert verdict(page, "s62") == "reproduced"
    assert verdict(page, "fig5") == "reproduced" and images(section(page, "fig5"))
    e6 = section(page, "e6")
    assert 'data-verdict="reproduced"><td>x_goal = 0.3: AutoSafe outperforms Simplex' in e6
    (results / "cartpole" / "autosafe@x_goal=0.3").rename(results / "cartpole" / "tmp")
    (results / "cartpole" / "autosafe@x_goal=0.0").rename(
        results / "cartpole" / "autosafe@x_goal=0.3"
    )
    (results / "cartpole" / "tmp").rename(results / "cartpole" / "autosafe@x_goal=0.0")
    swapped = build(results, tmp_path)  # now T falls as the goal moves away
    assert verdict(swapped, "s62") == "contradicted"
    assert verdict(swapped, "fig5") == "contradicted"


def test_the_figure_4_runs_stand_for_cartpoles_own_goal_unless_a_run_sets_it(tmp_path):
    from experiments.report import default_goal

    assert default_goal() == 0.1  # the fixture's plain cart-pole runs train x_goal = 0.1
    results = fixture_results(tmp_path / "results")
    for goal in (0.0, 0.3):
        for method in ("autosafe", "simplex"):
            write_goal_run(results, method, goal, 200)
    e6 = section(build(results, tmp_path), "e6")
    # AutoSafe's Figure 4 run (final 400 and 410) beats Simplex's (300 and 310) at 0.1
    assert 'data-verdict="reproduced"><td>x_goal = 0.1: AutoSafe outperforms Simplex' in e6
    assert "the runs at it are the Figure 4 runs of AutoSafe and Simplex" in e6
    page = build(results, tmp_path)
    assert "--env x_goal=0.1" not in section(page, "missing")
    assert "--env x_goal=0.2" in section(page, "missing")

    # an explicit run at the default goal takes the plain run's place
    write_goal_run(results, "autosafe", 0.1, 100)
    e6 = section(build(results, tmp_path), "e6")
    assert "Figure 4 runs of Simplex (the same task" in e6
    assert 'data-verdict="reproduced"><td>x_goal = 0.1: AutoSafe outperforms' not in e6


def test_combine_verdicts():
    assert combine_verdicts(["missing", "missing"]) == "missing"
    assert combine_verdicts(["reproduced", "reproduced"]) == "reproduced"
    assert combine_verdicts(["reproduced", "missing"]) == "partly reproduced"
    assert combine_verdicts(["not reproduced", "contradicted"]) == "not reproduced"
    assert combine_verdicts(["contradicted", "missing"]) == "contradicted"
    assert combine_verdicts(["reproduced", "not reproduced"]) == "partly reproduced"


def test_the_conflict_check_names_only_the_goals_it_lacks():
    from experiments.report import conflict_check

    assert conflict_check({}).reason == "no AutoSafe run at x_goal = 0 or 0.3"
    only_near = conflict_check({0.0: None})  # the run itself is not read before both exist
    assert only_near.verdict == "missing" and only_near.reason == "no AutoSafe run at x_goal = 0.3"


def test_the_quadruped_warmup_remark_compares_the_runs_with_and_without_it(tmp_path):
    """§6.1's quadruped remark: AutoSafe's violations in the steps the no-warm-up runs trained,
    with the warm-up (the Figure 4 run) against without (kept by ``make panels``); missing,
    with the command, until the no-warm-up runs exist."""
    from experiments.report import WARMUP_CLAIM, no_warmup_dir

    results = tmp_path / "results"
    returns = [[100, 300, 400], [120, 320, 410]]
    write_run(
        results, "quadruped", "autosafe", eval_return=returns, train_violations=[[0, 1, 1]] * 2
    )
    write_run(results, "quadruped", "sac", eval_return=returns, train_violations=[[0, 3, 5]] * 2)
    row = 'data-verdict="{}"><td>' + html.escape(WARMUP_CLAIM)
    page = build(results, tmp_path)
    assert row.format("missing") in section(page, "fig4-quadruped")
    missing = section(page, "missing")
    assert "--warmup-steps 0 --steps 100000" in missing
    assert "matmul_dtype" not in missing  # the command runs alike on every CPU

    without = no_warmup_dir(results)
    assert without == results / "units" / "seed0-no-warmup" / "quadruped" / "autosafe"
    write_run(without.parents[1], "quadruped", "autosafe", eval_return=returns,
              train_violations=[[1, 2, 2], [0, 1, 2]])  # fmt: skip
    fig4 = section(build(results, tmp_path), "fig4-quadruped")
    assert row.format("reproduced") in fig4  # 2 with the warm-up, 4 without
    assert "2 (1, 1) training violations with our warm-up" in fig4

    shutil.rmtree(without)
    write_run(without.parents[1], "quadruped", "autosafe", eval_return=returns,
              train_violations=[[0, 0, 0]] * 2)  # fmt: skip
    assert row.format("contradicted") in section(build(results, tmp_path), "fig4-quadruped")


def test_the_cbf_claims_follow_violations_return_and_infeasible_share(tmp_path):
    """E.5 on cart-pole: fewer violations than SAC reproduces the claim and more contradicts it;
    Simplex beating CBF's return reproduces the second claim; the infeasible share decides the
    third."""
    results = fixture_results(tmp_path / "results", simplex_wins=True)
    write_run(
        results, "cartpole", "sac", eval_return=[[1, 2, 3]] * 2, train_violations=[[5, 9, 9]] * 2
    )
    write_run(results, "cartpole", "cbf", eval_return=[[1, 50, 100], [1, 60, 110]],
              train_violations=[[1, 2, 2]] * 2, infeasible_steps=[[100, 10, 0]] * 2)  # fmt: skip
    e5 = section(build(results, tmp_path), "e5")
    row = 'data-verdict="{}"><td>cart-pole: CBF'
    assert (row + " has fewer training violations").format("reproduced") in e5
    assert "CBF 4 against SAC 18 (all seeds)." in e5
    assert (row + "&#x27;s return stays below").format("reproduced") in e5
    assert (row + "&#x27;s QP is frequently infeasible").format("reproduced") in e5
    assert "4 of the filter&#x27;s 8 rows (those on x, theta) have L_g h = 0" in e5
    assert "only the entropy" not in e5  # intervention_rate not logged: no gradient note

    shutil.rmtree(results / "cartpole" / "cbf")
    write_run(results, "cartpole", "cbf", eval_return=[[1, 50, 100], [1, 60, 110]],
              train_violations=[[9, 20, 30]] * 2, infeasible_steps=[[0, 0, 0]] * 2,
              intervention_rate=[[0.9, 0.9, 0.6]] * 2, entropy=[[3.7, 3.5, 3.4]] * 2)  # fmt: skip
    e5 = section(build(results, tmp_path), "e5")
    assert "on 80 % of CBF&#x27;s training steps; its derivative in a_theta is zero" in e5
    assert "(its entropy: 3.7 after the first chunk, 3.4 at the end)" in e5
    assert (row + " has fewer training violations").format("contradicted") in e5
    assert (row + "&#x27;s QP is frequently infeasible").format("not reproduced") in e5


def test_cbf_reach_finds_cartpoles_unmovable_rows_and_its_force_range():
    """Cart-pole's envelope: the x and theta rows have no action term (relative degree 2); at
    e = 0 its velocity rows allow |F| <= k (6 m/s) / 1.0025 = 2.99 N of the 30 N box, and they
    forbid the safe controller's action almost everywhere inside the envelope; the quadrotor's
    allow it everywhere."""
    from experiments.report import action_box, cbf_reach

    reach = cbf_reach("cartpole", ENVELOPES)
    assert (reach.rows, reach.unmovable_rows, reach.unmovable) == (8, 4, ("x", "theta"))
    assert reach.interval == pytest.approx((-2.99, 2.99), abs=0.01)
    assert reach.box_share == pytest.approx(2.99 / 30, abs=0.005)
    assert reach.safe_forbidden > 0.9  # K e needs up to 30 N inside the envelope
    assert cbf_reach("quadrotor", ENVELOPES).safe_forbidden < 0.01
    assert cbf_reach("no-such-task", ENVELOPES) is None
    rows = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 2.0], [0.0, -1.0]])
    assert action_box(rows, np.array([1.0, 2.0, 3.0, 4.0])) is None  # a scaled row
    low, high = action_box(rows[:2, :1], np.array([1.0, 2.0]))
    assert (low.tolist(), high.tolist()) == ([-2.0], [1.0])


def family_fixture(root: Path, sac_wins: bool) -> dict[str, str]:
    """Cart-pole (``fixture_results``) with SAC and the Residual beside AutoSafe and Simplex,
    glucose with AutoSafe and the Residual, the quadrotor with AutoSafe and a SAC that barely
    progresses; the checks of ``families_section`` by claim -> verdict. ``sac_wins``: SAC ends
    above every cart-pole method with no violation, and AutoSafe violates."""
    from experiments.report import families_section

    fixture_results(root, simplex_wins=sac_wins)
    sac = [[50, 500, 600], [60, 510, 610]] if sac_wins else [[50, 200, 250], [60, 210, 260]]
    sac_violations = [[0, 0, 0]] * 2 if sac_wins else [[5, 9, 9], [4, 8, 8]]
    write_run(root, "cartpole", "sac", eval_return=sac, train_violations=sac_violations)
    residual = [[50, 300, 402], [60, 310, 404]]
    write_run(
        root, "cartpole", "residual", eval_return=residual, train_violations=[[1] * 3, [0] * 3]
    )
    for name, returns in (("autosafe", [-40, -20, -10]), ("residual", [-40, -30, -30])):
        write_run(root, "glucose", name, eval_return=[returns] * 2, train_violations=[[0] * 3] * 2)
    quadrotor = {"autosafe": [100, 500, 900], "sac": [10, 20, 30]}
    for name, returns in quadrotor.items():
        write_run(
            root, "quadrotor", name, eval_return=[returns] * 2, train_violations=[[0] * 3] * 2
        )
    return {c.claim: c.verdict for c in families_section(root).checks}


def test_the_families_progress_and_residual_remarks_follow_the_data(tmp_path):
    """§6.1: the (model-based, model-free) pairs decide the families' verdict both ways, SAC's
    gain against AutoSafe's the progress remark, the Residual's return against AutoSafe's its
    remarks; a task without one of the families says so."""
    verdicts = family_fixture(tmp_path / "a", sac_wins=False)
    family = "the model-based methods beat the model-free ones in return and in safety."
    assert verdicts[f"cart-pole: {family}"] == "reproduced"  # 3 of 3 pairs, both ways
    assert verdicts[f"glucose: {family}"] == "missing"  # no model-free run
    assert verdicts[f"quadrotor: {family}"] == "partly reproduced"  # returns: a win; safety: tie
    progress = "the model-free methods rarely make meaningful progress within the budget."
    assert verdicts[f"quadrotor: {progress}"] == "reproduced"  # SAC gains 20 of AutoSafe's 800
    assert verdicts[f"quadruped: {progress}"] == "missing"
    residual = {k.split(":")[0]: v for k, v in verdicts.items() if "Residual" in k}
    assert residual == {"cart-pole": "reproduced", "glucose": "reproduced", "quadruped": "missing"}
    flipped = family_fixture(tmp_path / "b", sac_wins=True)
    assert flipped[f"cart-pole: {family}"] == "contradicted"  # SAC wins every return and ties or
    # wins on safety: AutoSafe's 2 violations and the Residual's 1 against none
