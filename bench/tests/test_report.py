"""bench.report: a results file keeps one section per configuration, replaced in place by a new run."""

import argparse

import pytest

from bench import report


def test_a_run_replaces_its_configurations_section_and_keeps_the_others(tmp_path):
    path = tmp_path / "speed.md"
    report.write_section(path, "Speed", "How: timed.", "GPU, B = 1", "speed batch=1", ["- first run", "", "| a |"])
    report.write_section(path, "Speed", "How: timed.", "GPU, B = 16", "speed batch=16", ["- other configuration"])
    path.write_text(path.read_text().replace("- other configuration", "- other configuration\n\nRead by hand."))
    text = report.write_section(path, "Speed", "How: timed, medians.", "GPU, B = 1", "speed batch=1", ["- second run"])
    assert text == path.read_text()
    assert text.startswith("# Speed\n\nHow: timed, medians.\n\n## GPU, B = 1\n<!-- configuration: speed batch=1 -->\n")
    assert "first run" not in text and "- second run" in text
    assert text.index("- second run") < text.index("## GPU, B = 16")  # replaced where it stood
    assert "- other configuration\n\nRead by hand." in text  # another section is kept as it is
    assert [key for key, _ in report.split_sections(text)] == ["speed batch=1", "speed batch=16"]


def test_a_report_of_another_benchmark_or_a_section_in_the_lines_is_refused(tmp_path):
    other = tmp_path / "other.md"
    other.write_text("# Something else\n")
    with pytest.raises(ValueError, match="not this benchmark's results"):
        report.check_output(other, "Speed")
    with pytest.raises(ValueError, match="must end in .md"):
        report.check_output(tmp_path / "speed.txt", "Speed")
    with pytest.raises(ValueError, match="cannot start another section"):
        report.write_section(tmp_path / "speed.md", "Speed", "How.", "GPU", "speed", ["## a heading"])
    assert not (tmp_path / "speed.md").exists()


def test_configuration_lists_the_options_that_change_what_is_measured():
    args = argparse.Namespace(sizes=[128, 200], device="cuda", out="x.md", min_time=0.2)
    assert report.configuration("speed", args, ignore=("out", "min_time")) == "speed device=cuda sizes=128,200"
    with pytest.raises(ValueError, match="HTML comment"):
        report.configuration("speed", argparse.Namespace(note="a -- b"))


def test_table_rows_must_match_the_header():
    assert report.table(["a", "b"], [[1, "x"]]) == ["| a | b |", "| --- | --- |", "| 1 | x |"]
    with pytest.raises(ValueError, match="3 cells, the header 2"):
        report.table(["a", "b"], [[1, 2, 3]])


def test_the_header_names_machine_versions_date_and_command():
    lines = report.run_header("cpu", report.command("bench.speed", ["--sizes", "128"]), seconds=12.3)
    assert [line.split(":")[0] for line in lines] == ["- Machine", "- Versions", "- Date", "- Command"]
    assert lines[-1] == "- Command: `python -m bench.speed --sizes 128` (12 s)."
    assert "warpdrr " in lines[1] and "torch " in lines[1]
