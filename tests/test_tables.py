"""The one CSV writer: whole tables atomically, rows appended under the table's own header."""

from __future__ import annotations

import csv

from hmer_data.tables import append_csv, read_csv, write_csv


def test_a_table_holds_every_rows_columns_in_order_of_first_appearance(tmp_path):
    path = write_csv(tmp_path / "t.csv", [{"a": 1, "b": 2}, {"a": 3, "c": 4}])
    with path.open(newline="") as f:
        assert next(csv.reader(f)) == ["a", "b", "c"]
    assert read_csv(path) == [{"a": "1", "b": "2", "c": ""}, {"a": "3", "b": "", "c": "4"}]
    assert [p.name for p in tmp_path.iterdir()] == ["t.csv"]  # no temporary file left behind


def test_rewriting_a_table_replaces_it_whole(tmp_path):
    path = write_csv(tmp_path / "t.csv", [{"a": 1}, {"a": 2}, {"a": 3}])
    write_csv(path, [{"a": 9}])
    assert read_csv(path) == [{"a": "9"}]


def test_appended_rows_follow_the_existing_header(tmp_path):
    path = tmp_path / "t.csv"
    append_csv(path, {"epoch": 1, "loss": 0.5})
    append_csv(path, {"loss": 0.25, "epoch": 2})  # another key order: the header's order wins
    assert read_csv(path) == [{"epoch": "1", "loss": "0.5"}, {"epoch": "2", "loss": "0.25"}]
    write_csv(path, read_csv(path)[:1])
    append_csv(path, {"epoch": 2, "loss": 0.125})
    assert [r["epoch"] for r in read_csv(path)] == ["1", "2"]


def test_a_row_with_a_column_the_table_lacks_grows_the_table_instead_of_shifting_its_cells(tmp_path):
    path = write_csv(tmp_path / "t.csv", [{"update": 1, "loss": 0.5}])
    append_csv(path, {"update": 2, "loss": 0.25, "kl": 0.01})
    assert read_csv(path) == [{"update": "1", "loss": "0.5", "kl": ""}, {"update": "2", "loss": "0.25", "kl": "0.01"}]
