"""``timings.json``: one record per sitting of a run, and ``done.json``'s timings over all."""

from __future__ import annotations

import json

import pytest

from autosafe_jax.sittings import (
    TIMINGS_NAME,
    begin_sitting,
    done_summary,
    note_chunk,
    read_sittings,
)


def test_two_sittings_with_other_programs_count_by_their_work(tmp_path):
    """A grid sitting (6 runs x 100 steps per chunk) then a lone one (2 x 100): the rate is the
    total seed-steps over the total seconds, the median is taken over chunk rates, compile time
    is the first sitting's, and devices and program are the last's."""
    said: list[str] = []
    first = begin_sitting(tmp_path, 30.0, 600, 2, said.append, program="autosafe+sac")
    note_chunk(tmp_path, first, 0, 2.0)
    note_chunk(tmp_path, first, 1, 3.0)
    second = begin_sitting(tmp_path, 1.5, 200, 1, said.append)
    note_chunk(tmp_path, second, 2, 4.0)
    assert (first, second, said) == (0, 1, [])
    summary = done_summary(read_sittings(tmp_path))
    assert summary["compile_s"] == 30.0 and summary["chunks_timed"] == 3
    assert summary["seed_steps_per_s"] == pytest.approx(1400 / 9.0)
    assert summary["median_seed_steps_per_s"] == pytest.approx(200.0)  # of 300, 200 and 50
    assert summary["mean_chunk_s"] == pytest.approx(3.0) and summary["devices"] == 1
    assert "program" not in summary
    assert [s["chunks"] for s in summary["sittings"]] == [[0, 1], [2, 2]]
    assert summary["sittings"][0]["program"] == "autosafe+sac"
    assert summary["sittings"][0]["seed_steps_per_s"] == pytest.approx(1200 / 5.0)


@pytest.mark.parametrize(
    "damaged", ["{", '{"other": []}', '{"sittings": [{"compile_s": 1.0}]}', '{"sittings": [3]}']
)
def test_a_timings_file_that_is_not_ours_is_refused_naming_it(tmp_path, damaged):
    (tmp_path / TIMINGS_NAME).write_text(damaged)
    with pytest.raises(ValueError, match=f"{TIMINGS_NAME} is not a timings file"):
        read_sittings(tmp_path)


def test_a_damaged_timings_file_is_named_moved_aside_and_the_run_goes_on(tmp_path):
    (tmp_path / TIMINGS_NAME).write_text('{"sittings": 3}')
    said: list[str] = []
    assert begin_sitting(tmp_path, 2.0, 100, 1, said.append) == 0
    assert len(said) == 1 and f"moved to {tmp_path / (TIMINGS_NAME + '.damaged')}" in said[0]
    assert (tmp_path / f"{TIMINGS_NAME}.damaged").read_text() == '{"sittings": 3}'
    assert json.loads((tmp_path / TIMINGS_NAME).read_text())["sittings"][0]["compile_s"] == 2.0


def test_no_sittings_give_no_rates():
    summary = done_summary([])
    assert summary["seed_steps_per_s"] is None and summary["chunks_timed"] == 0
    assert summary["sittings"] == []
