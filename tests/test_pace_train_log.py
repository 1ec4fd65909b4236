"""The training run's progress.csv: a resumed run keeps every old row when a column is added."""
import csv

import pytest

from trace_pace_addon.pace.train import LOG_COLUMNS, _open_log


def test_a_log_from_before_the_symmetry_column_keeps_its_rows_and_gains_the_new_columns(tmp_path):
    path = tmp_path / "progress.csv"
    old = LOG_COLUMNS[:LOG_COLUMNS.index("symmetry")]
    pad = [""] * (len(LOG_COLUMNS) - len(old))
    with path.open("w", newline="") as f:
        csv.writer(f).writerows([old, [str(i) for i in range(len(old))], ["9"] * len(old)])
    with _open_log(path) as f:
        csv.writer(f).writerow(["1"] * len(LOG_COLUMNS))
    rows = list(csv.reader(path.open()))
    assert rows[0] == LOG_COLUMNS
    assert rows[1] == [str(i) for i in range(len(old))] + pad
    assert rows[2] == ["9"] * len(old) + pad and rows[3] == ["1"] * len(LOG_COLUMNS)


def test_a_new_log_gets_the_header_and_a_foreign_one_is_refused(tmp_path):
    with _open_log(tmp_path / "new.csv"):
        pass
    assert next(csv.reader((tmp_path / "new.csv").open())) == LOG_COLUMNS
    (tmp_path / "other.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="unknown columns"):
        _open_log(tmp_path / "other.csv")
    assert (tmp_path / "other.csv").read_text() == "a,b\n1,2\n"
