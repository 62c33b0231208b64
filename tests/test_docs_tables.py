"""The docs' tables of numbers are generated from the committed results (``make publish``), so a
table in README.md or docs/ can never disagree with ``docs/results/``: each generated block is
recomputed here and compared with the text, and a stale number is caught and rewritten."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from experiments.publish import (
    BLOCK,
    documents,
    refresh,
    render,
    rewrite_tables,
    stale_blocks,
    tables_main,
)

ROOT = Path(__file__).parent.parent
RESULTS = ROOT / "docs" / "results"

# Pages whose tables of run data must all be generated, and the blocks each must hold.
REQUIRED = {
    "README.md": {
        "cartpole:summary",
        "glucose:summary",
        "deploy-demo:deploy",
        "mismatch/quadrotor:mismatch",
        "quadrotor:summary",
        "quadruped:summary",
        "../bench:speed",
    },
    "docs/deployment.md": {"deploy-demo:deploy", "../bench:latency"},
    "docs/results.md": {"pilot:runs"},
    "docs/status.md": {"units:runs"},
    "docs/results-cartpole.md": {"cartpole:curve", "cartpole:timing"},
    "docs/results-glucose.md": {"glucose:curve", "glucose:timing"},
    "docs/results-quadrotor.md": {"quadrotor:curve", "quadrotor:timing", "quadrotor:intervention"},
    "docs/results-quadruped.md": {"quadruped:curve", "quadruped:timing", "quadruped:intervention"},
    "docs/results-mismatch.md": {
        "mismatch:safe-controller",
        "mismatch/quadrotor:mismatch",
        "mismatch/cartpole:mismatch",
        "mismatch/glucose:mismatch",
    },
}


def blocks(text: str) -> set[str]:
    return {f"{m['source']}:{m['kind']}" for m in BLOCK.finditer(text)}


def test_every_generated_table_equals_the_committed_data():
    checked = 0
    for path in documents(ROOT):
        text = path.read_text()
        stale = stale_blocks(text, RESULTS, str(path))
        assert not stale, (
            f"{path.relative_to(ROOT)}: tables {stale} differ from docs/results; "
            "run `python -m experiments.publish --tables-only`"
        )
        assert refresh(text, RESULTS, str(path)) == text
        checked += len(blocks(text))
    assert checked >= sum(map(len, REQUIRED.values()))


@pytest.mark.parametrize("page", sorted(REQUIRED))
def test_results_pages_hold_their_generated_tables_and_no_hand_written_one(page):
    text = (ROOT / page).read_text()
    assert blocks(text) >= REQUIRED[page]
    outside = BLOCK.sub("", text)
    in_code = re.sub(r"```.*?```", "", outside, flags=re.S)
    hand_made = [
        line
        for line in in_code.splitlines()
        if line.startswith("|") and re.search(r"\d", line.replace("|", ""))
    ]
    assert not hand_made, f"{page}: a table with numbers outside a generated block: {hand_made}"


def copy_docs(tmp_path: Path) -> Path:
    """A repository with this one's README and results pages (the data stays where it is)."""
    repo = tmp_path / "repo"
    (repo / "docs").mkdir(parents=True)
    for page in REQUIRED:
        shutil.copy(ROOT / page, repo / page)
    return repo


def test_a_stale_number_is_detected_and_rewritten(tmp_path):
    repo = copy_docs(tmp_path)
    readme = repo / "README.md"
    fresh = readme.read_text()
    row = re.search(r"^\| AdaLam \| (\d+) ± ", fresh, flags=re.M)
    assert row, "the README's cart-pole table has no AdaLam row"
    wrong = str(int(row[1]) + 1)
    stale = fresh[: row.start(1)] + wrong + fresh[row.end(1) :]
    readme.write_text(stale)

    assert stale_blocks(stale, RESULTS) == ["cartpole:summary"]
    assert tables_main(repo, RESULTS, check=True) == 1
    assert readme.read_text() == stale  # --check writes nothing
    assert rewrite_tables(repo, RESULTS) == [readme]
    assert readme.read_text() == fresh
    assert tables_main(repo, RESULTS, check=True) == 0
    assert rewrite_tables(repo, RESULTS) == []  # nothing left to rewrite


def test_a_block_is_filled_from_empty_and_follows_the_data(tmp_path):
    results = tmp_path / "results"
    shutil.copytree(RESULTS / "glucose" / "autosafe", results / "toy" / "autosafe")
    page = "intro\n\n<!-- table:toy:summary -->\n<!-- /table -->\n\nafter\n"
    filled = refresh(page, results)
    assert filled.startswith("intro\n\n<!-- table:toy:summary -->\n| method |")
    assert filled.endswith("<!-- /table -->\n\nafter\n")
    assert "| AutoSafe | -11.7 ± 1.1 | 0 |" in filled

    # One seed's final evaluation moves: the table moves with it, and the old text is stale.
    metrics = results / "toy" / "autosafe" / "metrics.jsonl"
    rows = [json.loads(line) for line in metrics.read_text().splitlines()]
    last = max(r["chunk"] for r in rows)
    final = [r for r in rows if r["chunk"] == last]
    for r in final:
        if r["seed_index"] == 0:
            r["eval_return"] -= 50.0
    metrics.write_text("".join(json.dumps(r) + "\n" for r in rows))
    mean = sum(r["eval_return"] for r in final) / len(final)
    assert stale_blocks(filled, results) == ["toy:summary"]
    assert f"| AutoSafe | {mean:.1f} ± " in refresh(filled, results)


def test_indented_examples_are_not_blocks_and_bad_blocks_are_errors(tmp_path):
    example = "    <!-- table:cartpole:summary -->\n    ...\n    <!-- /table -->\n"
    assert refresh(example, RESULTS) == example
    with pytest.raises(ValueError, match="no '<!-- /table -->'"):
        refresh("<!-- table:cartpole:summary -->\n| a |\n", RESULTS)
    with pytest.raises(ValueError, match=r"line 2: unknown table kind 'nope'"):
        refresh("x\n<!-- table:cartpole:nope -->\n<!-- /table -->\n", RESULTS)
    with pytest.raises(ValueError, match="no results directory"):
        render(RESULTS, "no-such-task", "summary")


def test_the_peak_table_gives_the_products_ceiling_only_where_the_update_flops_are_known(tmp_path):
    by_devices = {
        "1": {"mix_gflops": 50.0, "chain_gflops": {"1": 40.0}},
        "2": {"mix_gflops": 120.0, "chain_gflops": {"1": 110.0}},
    }
    measured = tmp_path / "peak.json"
    measured.write_text(
        json.dumps({"peak": {"by_devices": by_devices}, "flops": {"update_flops": 3e8}})
    )
    rows = render(tmp_path, "peak.json", "peak").splitlines()
    assert rows[0].endswith("| seed-steps/s if one update (300 MFLOP) ran at the mix |")
    # 120 GFLOP/s over 3e8 FLOP an update: 400 updates, one per seed-step.
    assert rows[2:] == ["| 1 | 50 | 40 | 167 |", "| 2 | 120 | 110 | 400 |"]

    # Without the flops section there is nothing to divide by, and no ceiling column.
    measured.write_text(json.dumps({"peak": {"by_devices": by_devices}}))
    rows = render(tmp_path, "peak.json", "peak").splitlines()
    assert "ran at the mix" not in rows[0] and rows[3] == "| 2 | 120 | 110 |"


def test_the_speed_table_puts_each_machines_grid_beside_its_products_ceiling(tmp_path, monkeypatch):
    import experiments.publish as publish

    pairs = (("bench.json", "bench.json"), ("grid-avx2-pairs.json", "peak-avx2.json"))
    monkeypatch.setattr(publish, "SPEED_MEASUREMENTS", pairs)

    def grid(rate, single, flags, bfloat16=None):
        programs = [{"methods": ["autosafe", "sac"], "runs": 10}, {"methods": ["lag"], "runs": 5}]
        numbers = {"grid_seed_steps_per_s": rate, "single_seed_steps_per_s": single}
        numbers.update(grid_speedup=rate / single, grid_compile_s=40.2)
        numbers["programs"] = {"grid": programs}
        if bfloat16:
            speedup = bfloat16 / single
            numbers["by_dtype"] = {"bfloat16": dict(grid_seed_steps_per_s=bfloat16)}
            numbers["by_dtype"]["bfloat16"].update(grid_speedup=speedup, grid_compile_s=50.0)
        meta = {"cpu": "CPU", "when": "2026-12-22T08:00:00+00:00", **flags}
        return {"meta": meta, "grid": {"cartpole": numbers}}

    counts = {"cartpole": {"autosafe": 2e8, "sac": 2e8, "lag": 5e8}}
    own = {"task": "cartpole", "method": "autosafe", "update_flops": 2e8, "jax_version": "0.9.2"}

    def peak(mix_two_devices, with_counts):
        by_devices = {"1": {"mix_gflops": 60.0}, "2": {"mix_gflops": mix_two_devices}}
        flops = {**own, "method_update_flops": counts} if with_counts else dict(own)
        return {"peak": {"by_devices": by_devices}, "flops": flops}

    files = {
        "bench.json": {
            **grid(300.0, 250.0, {"cpu_flags": ["avx512f"]}, bfloat16=420.0),
            **peak(100.0, True),
        },
        "grid-avx2-pairs.json": grid(340.0, 310.0, {"cpu_flags": ["avx2", "fma"]}),
        "peak-avx2.json": peak(45.0, False),  # its counts come from method-flops.json
        "method-flops.json": {"flops": {**own, "method_update_flops": counts}},
    }
    for name, data in files.items():
        (tmp_path / name).write_text(json.dumps(data))
    rows = render(tmp_path, "", "speed").splitlines()[2:]
    # The ceiling is the fastest mix (two devices on one machine, one on the other: XLA's one
    # device already spreads a product over the cores) over the sweep's mean update: 5 runs of
    # each of autosafe and sac at 2e8 FLOPs and 5 of lag at 5e8 average 3e8, so 1e11 / 3e8 = 333
    # seed-steps/s and 6e10 / 3e8 = 200.
    assert rows == [
        "| CPU (avx512f), 2026-12-22 | cartpole | float32 | 300 | 250 | 1.20x | 40 | 333 |",
        "| CPU (avx512f), 2026-12-22 | cartpole | bfloat16 | 420 | 250 | 1.68x | 50 |  |",
        "| CPU (avx2+fma), 2026-12-22 | cartpole | float32 | 340 | 310 | 1.10x | 40 | 200 |",
    ]

    # Counts made under another jax, or that disagree with the peak file's own, are refused.
    files["method-flops.json"]["flops"]["jax_version"] = "0.4.0"
    (tmp_path / "method-flops.json").write_text(json.dumps(files["method-flops.json"]))
    with pytest.raises(SystemExit, match=r"method-flops.json: counts cartpole/autosafe as 2000"):
        render(tmp_path, "", "speed")


def test_the_side_by_side_table_shows_each_process_and_the_pairs_sum(tmp_path):
    one, pinned = "one program, 2 devices", "two processes, pinned"
    numbers = {
        "points": {
            one: [{"seed_steps_per_s": 180.0}],
            pinned: [{"seed_steps_per_s": 110.4}, {"seed_steps_per_s": 105.2}],
        },
        "seed_steps_per_s": {one: 180.0, pinned: 215.6},
        "against_one_program": {one: 1.0, pinned: 215.6 / 180.0},
    }
    (tmp_path / "side.json").write_text(json.dumps({"side-by-side": {"quadruped": numbers}}))
    rows = render(tmp_path, "side.json", "side-by-side").splitlines()[2:]
    assert rows == [
        "| quadruped | one program, 2 devices |  | 180 | 1.00x |",
        "| quadruped | two processes, pinned | 110 + 105 | 216 | 1.20x |",
    ]
