"""experiments/side_by_side.py's table and its reading of the authors' timer (the timed
runs themselves are not part of the tests)."""

import pytest

from experiments.side_by_side import parse_authors_line, table


def test_parse_authors_line_reads_the_rate():
    out = "noise\nAUTHORS steps_per_s=134.500 steps=3600 env=InvertedPendulum-v4\n"
    assert parse_authors_line(out) == 134.5
    with pytest.raises(SystemExit):
        parse_authors_line("no rate here")


def test_table_gives_medians_ranges_and_ratios_to_the_authors_best():
    results = {
        ("pendulum", "authors", 1): [130.0, 140.0, 135.0],
        ("pendulum", "authors", 2): [150.0],
        ("pendulum", "ours", 1): [300.0, 290.0, 310.0],
        ("pendulum", "ours", 20): [450.0],
    }
    text = table(results, ["pendulum", "fetch_reach"])
    rows = text.splitlines()
    assert rows[0].startswith("| env | authors, 1 process | authors, 2 processes (sum) | ours, 1 run |")
    assert rows[2] == "| pendulum | 135 (130-140) | 150 | 300 (290-310) | 450 | 2.00x | 3.00x |"
    assert rows[3] == "| fetch_reach |  |  |  |  |  |  |"
