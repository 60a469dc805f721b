"""Shared plumbing for the benchmark scripts: machine description and BENCHMARKS.md sections.

Each benchmark owns one section of BENCHMARKS.md, delimited by HTML comment markers, and
rewrites only that section, so benchmarks can be rerun in any order.
"""

from __future__ import annotations

import datetime
import io
import os
import platform
import resource
import shlex
import subprocess
import sys
import tarfile
from pathlib import Path

BENCHMARKS_MD = Path(__file__).resolve().parent.parent / "BENCHMARKS.md"


def machine_description() -> str:
    """One line naming the CPU, the core count and the memory of this machine."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    mem_gib = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return f"{cpu}, {os.cpu_count()} cores, {mem_gib:.0f} GiB, Python {platform.python_version()}"


def command_line() -> str:
    """The command that ran this script, as a user would type it from the repository root."""
    script = Path(sys.argv[0])
    try:
        script = script.resolve().relative_to(BENCHMARKS_MD.parent)
    except ValueError:
        pass
    return "python " + " ".join(shlex.quote(a) for a in [str(script), *sys.argv[1:]])


def peak_rss_mib() -> float:
    """Peak resident memory of this process so far, in MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def markdown_table(header: list[str], rows: list[list[object]]) -> str:
    """A GitHub markdown table; floats are printed as given by the caller."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def write_section(key: str, title: str, body: str) -> None:
    """Replace (or append) the section ``key`` of BENCHMARKS.md with ``body``.

    The section is stamped with the command line, the machine and the date.
    """
    start, end = f"<!-- begin {key} -->", f"<!-- end {key} -->"
    stamp = (
        f"Command: `{command_line()}`  \n"
        f"Machine: {machine_description()}  \n"
        f"Date: {datetime.date.today().isoformat()}"
    )
    section = f"{start}\n## {title}\n\n{stamp}\n\n{body.strip()}\n{end}"
    text = BENCHMARKS_MD.read_text() if BENCHMARKS_MD.exists() else "# Benchmarks\n"
    if start in text and end in text:
        before, rest = text.split(start, 1)
        _, after = rest.split(end, 1)
        text = before + section + after
    else:
        text = text.rstrip("\n") + "\n\n" + section + "\n"
    BENCHMARKS_MD.write_text(text)


def export_commit(revision: str, folder: Path) -> str:
    """``colmap_sdr/`` of ``revision`` (git archive) into ``folder``; returns the short commit
    id. Import it by putting ``folder`` first on ``sys.path`` (or a child's)."""
    git = ["git", "-C", str(BENCHMARKS_MD.parent)]
    sha = subprocess.run([*git, "rev-parse", "--short", f"{revision}^{{commit}}"], check=True,
                         capture_output=True, text=True).stdout.strip()
    archive = subprocess.run([*git, "archive", sha, "colmap_sdr"], check=True,
                             capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(folder)
    return sha


def publish(key: str, title: str, body: str, *, write: bool) -> None:
    """Print a benchmark's table, and write it as the section ``key`` of BENCHMARKS.md when
    ``write`` (the scripts' ``--no_write`` leaves the file alone)."""
    print(body)
    if write:
        write_section(key, title, body)
