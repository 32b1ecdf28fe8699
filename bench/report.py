"""The one writer of the markdown results in ``bench/results/``.

A results file holds the current state of one benchmark: a title, a short "how measured" that the
benchmark owns, then one section per configuration, the newest run of it. Every section starts with
the same header (machine, versions, date, command). Writing a run replaces the section of
the same configuration and keeps the others, so a file never grows by appending; git keeps the
history. A section is found again by the configuration line this module writes under its heading, an
HTML comment (not shown when the markdown is rendered)::

    ## GPU, 128 x 128 and 200 x 200
    <!-- configuration: drr_speed batches=1,256 device=cuda ... -->

Used by every script in ``bench/``::

    from bench import report

    out = report.check_output(args.out, TITLE)          # before any work
    ...
    lines = report.run_header(device, report.command("bench.intensity", argv), seconds=elapsed)
    lines += ["", *report.table(["start", "cases"], [["identity", 200]])]
    report.write_section(out, TITLE, HOW_MEASURED, heading, report.configuration("intensity", args), lines)
"""

from __future__ import annotations

import argparse
import datetime
import re
import shlex
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

import torch

from bench.environment import machine_description, versions
from warpdrr.outputs import atomic_write_text
from warpdrr.outputs import check_output as check_writable

MARKER = re.compile(r"^<!-- configuration: (.*) -->$")


def command(module: str, argv: Sequence[str] | None = None) -> str:
    """The command line of this run, ``python -m <module> <arguments>`` (``argv``, or the process's)."""
    arguments = list(sys.argv[1:] if argv is None else argv)
    return " ".join(["python", "-m", module, shlex.join(arguments)]).strip()


def run_header(
    device: torch.device | str,
    command_line: str,
    *,
    extra_versions: Iterable[str] = (),
    seconds: float | None = None,
    load_at_start: float | None = None,
) -> list[str]:
    """The lines every section starts with: machine, versions, date, command (and its run time in
    seconds, if given). ``extra_versions`` names packages besides python, torch, warp and warpdrr;
    ``load_at_start`` is the CPU load average when the run began (CPU timings on shared machines).
    Which code ran is the commit that wrote the section (git log of the results file)."""
    took = f" ({seconds:.0f} s)" if seconds is not None else ""
    return [
        f"- Machine: {machine_description(device, load_at_start)}.",
        f"- Versions: {versions(*extra_versions)}.",
        f"- Date: {datetime.date.today().isoformat()}.",
        f"- Command: `{command_line}`{took}.",
    ]


def table(columns: Sequence[str], rows: Iterable[Sequence]) -> list[str]:
    """A markdown table: a header row of ``columns``, then one row per item of ``rows`` (cells are
    written with ``str``; format numbers before)."""
    lines = ["| " + " | ".join(columns) + " |", "|" + " --- |" * len(columns)]
    for row in rows:
        cells = [str(cell) for cell in row]
        if len(cells) != len(columns):
            raise ValueError(f"a table row has {len(cells)} cells, the header {len(columns)}: {cells}")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def configuration(benchmark: str, args: argparse.Namespace, ignore: Iterable[str] = ()) -> str:
    """The configuration a section is filed under: the benchmark's name and its options, sorted,
    without those in ``ignore`` (where the output goes, timing knobs: what does not change what is
    measured). Lists are joined by commas, so ``--sizes 128 200`` reads ``sizes=128,200``."""
    skipped = set(ignore)
    parts = [benchmark]
    for name, value in sorted(vars(args).items()):
        if name in skipped:
            continue
        if isinstance(value, (list, tuple)):
            value = ",".join(str(v) for v in value)
        parts.append(f"{name}={value}")
    text = " ".join(parts)
    if "--" in text or "\n" in text:
        raise ValueError(f"a configuration cannot hold '--' or a newline (it is written in an HTML comment): {text!r}")
    return text


def check_output(path, title: str) -> Path:
    """Check, before any work, that ``path`` can take a section: a ``.md`` file in a writable folder
    that is new or is a report of the benchmark titled ``title`` (another file is not overwritten)."""
    path = check_writable(path, suffixes=(".md",), overwrite=True, what="report")
    if path.exists():
        first = path.read_text(encoding="utf-8").split("\n", 1)[0]
        if first != f"# {title}":
            raise ValueError(f"report {str(path)!r} starts with {first!r}, not '# {title}': not this benchmark's results")
    return path


def split_sections(text: str) -> list[tuple[str | None, list[str]]]:
    """The sections of a report, in order: (configuration or None, the section's lines from its
    ``## `` heading on). Lines before the first heading (title, how measured) are left out."""
    sections: list[tuple[str | None, list[str]]] = []
    for line in text.splitlines():
        if line.startswith("## "):
            sections.append((None, [line]))
        elif sections:
            key, lines = sections[-1]
            match = MARKER.match(line)
            if key is None and len(lines) == 1 and match:
                sections[-1] = (match.group(1), lines)
            lines.append(line)
    return sections


def write_section(path, title: str, how_measured: str, heading: str, key: str, lines: Sequence[str]) -> str:
    """Write one run into the report at ``path`` and return the whole report's text.

    The report gets ``# title`` and ``how_measured`` at its top (the benchmark's current text), then
    its sections: the one filed under ``key`` is replaced by ``## heading`` and ``lines`` in place (a
    new configuration goes last), every other section is kept as it is. Written atomically."""
    path = check_output(path, title)
    for text in (heading, *lines):
        if text.startswith("## ") or "\n## " in text:
            raise ValueError(f"a section's lines cannot start another section: {text.splitlines()[0]!r}")
    new = [f"## {heading}", f"<!-- configuration: {key} -->", "", *lines]
    sections = split_sections(path.read_text(encoding="utf-8")) if path.exists() else []
    keys = [k for k, _ in sections]
    if key in keys:
        sections[keys.index(key)] = (key, new)
    else:
        sections.append((key, new))
    body = ["\n".join(section).rstrip("\n") for _, section in sections]
    text = "\n\n".join([f"# {title}", how_measured.strip(), *body]) + "\n"
    atomic_write_text(path, text, overwrite=True)
    return text
