"""make test's file order (tests/conftest.py): the longest files go to the workers first."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

from conftest import LONGEST_FIRST, longest_first

HERE = Path(__file__).parent


def test_every_file_in_the_order_exists_once():
    """A renamed or removed file would silently fall to the end of the order."""
    assert len(set(LONGEST_FIRST)) == len(LONGEST_FIRST)
    missing = [name for name in LONGEST_FIRST if not (HERE / name).is_file()]
    assert not missing, f"LONGEST_FIRST names files that do not exist: {missing}"


def test_listed_files_go_first_and_each_file_keeps_its_order():
    def item(file: str, test: str) -> SimpleNamespace:
        return SimpleNamespace(path=HERE / file, name=test)

    items = [
        item("test_zeta.py", "a"),
        item(LONGEST_FIRST[1], "b1"),
        item("test_alpha.py", "c"),
        item(LONGEST_FIRST[0], "d1"),
        item(LONGEST_FIRST[1], "b2"),
        item(LONGEST_FIRST[0], "d2"),
    ]
    longest_first(items)
    assert [i.name for i in items] == ["d1", "d2", "b1", "b2", "a", "c"]
