"""The tables in README.md and docs/ are what `python -m benchmarks.docs_tables` writes from the results."""

from pathlib import Path

import pytest

from benchmarks import docs_tables

ROOT = Path(__file__).resolve().parents[1]
IDS = [f"{b.document}:{b.name}" for b in docs_tables.BLOCKS]


@pytest.mark.parametrize("block", docs_tables.BLOCKS, ids=IDS)
def test_generated_table_matches_its_files(block):
    text = (ROOT / block.document).read_text()
    committed = docs_tables.committed(text, block.name)  # the markers are there, once
    try:
        expected = block.render().rstrip("\n") + "\n"
    except docs_tables.Missing as why:
        pytest.skip(f"{why}: run `python -m benchmarks.docs_tables` once it is committed")
    assert committed == expected, (
        f"{block.document} {block.name} differs from its results files: "
        "run `python -m benchmarks.docs_tables`"
    )


def test_every_marker_belongs_to_a_block():
    known = {(b.document, b.name) for b in docs_tables.BLOCKS}
    for path in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        text = path.read_text()
        document = str(path.relative_to(ROOT))
        names = docs_tables.MARKER.findall(text)
        assert {(document, n) for n in names} <= known, document
        assert text.count("<!-- generated:") == text.count("<!-- end:"), document


def test_readme_stays_under_10_kb():
    assert len((ROOT / "README.md").read_bytes()) < 10 * 1024


def test_equal_cost_reads_the_histories():
    record = {
        "stationarity": {
            "histories": {
                "ours": {"cost": [10.0, 6.0, 5.0]},
                "diffilqrax": {"cost": [10.0, 8.0, 6.5, 5.5, 4.0]},
            }
        },
        "ours": {"solve": {"median_s": 3.0}, "iterations": 2},
        "diffilqrax": {"time_per_iteration_in_solve_s": 0.5},
    }
    eq = docs_tables.equal_cost(record)
    # The worse final cost is ours (5.0): diffilqrax reaches it at its iteration 4.
    assert eq == {"level": 5.0, "timed": False, "ours_iterations": 2, "theirs_iterations": 4, "ours_s": 3.0,
                  "theirs_s": 2.0}


def test_formatting():
    assert (
        docs_tables.ms({"median_s": 0.0097, "min_s": 0.0088, "max_s": 0.013, "repeats": 5})
        == "9.70 [8.80, 13.0] (5)"
    )
    assert docs_tables.ratio(176.98) == "177x" and docs_tables.ratio(1.44) == "1.4x"



def test_equal_cost_reads_the_timed_capped_solves_where_the_file_has_them():
    record = {"equal_cost": {"level": 5.2, "ours": {"iterations": 2, "solve": {"median_s": 1.5}},
                             "diffilqrax": {"iterations": 3, "solve": {"median_s": 2.5}}}}
    eq = docs_tables.equal_cost(record)
    assert eq == {"level": 5.2, "timed": True, "ours_iterations": 2, "theirs_iterations": 3, "ours_s": 1.5,
                  "theirs_s": 2.5}


def test_extrapolated_difference_cancels_the_h_squared_term():
    # D(h) = g + c h^2 exactly: the extrapolation from h / 10 and h recovers g; a kink (D off by a
    # constant at the larger step only) is left visible.
    g, c = 2.0, 3.0
    steps = [{"step": h, "central_difference_warm": g + c * h**2} for h in (1e-3, 1e-2)]
    assert docs_tables._extrapolated_error({"steps": steps, "gradient_along_direction": g}, 0) == "-"
    assert float(docs_tables._extrapolated_error({"steps": steps, "gradient_along_direction": g}, 1)) < 1e-12
    steps[1]["central_difference_warm"] += 0.5
    assert float(docs_tables._extrapolated_error({"steps": steps, "gradient_along_direction": g}, 1)) > 1e-3
