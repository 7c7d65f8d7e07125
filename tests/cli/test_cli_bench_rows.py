"""`piezo-hil bench --rows`: which rows a selection keeps (no row is run)."""

from __future__ import annotations

from piezo_hil.bench import all_rows, select_rows
from piezo_hil.procedures.bench_job import row_words


def test_row_words_split_on_semicolons_when_a_word_has_a_comma() -> None:
    assert row_words("Table 3.1,PID") == ("Table 3.1", "PID")
    assert row_words("harmonics 1,3,5; PID ;") == ("harmonics 1,3,5", "PID")
    assert row_words("") == ()


def test_a_word_with_commas_selects_only_its_rows() -> None:
    rows = all_rows()
    picked = select_rows(rows, row_words("time harmonics 1,3,5;PID"))
    names = [f"{r.case} | {r.controller}" for r in picked]
    assert names, "the selection kept nothing"
    assert all("time harmonics 1,3,5" in n or "PID" in n for n in names)
    assert any("time harmonics 1,3,5" in n for n in names) and any("PID" in n for n in names)
    # split on commas instead, "3" and "5" would match many other rows
    assert len(select_rows(rows, ("time harmonics 1", "3", "5"))) > len(picked)
    assert select_rows(rows, ()) == rows
