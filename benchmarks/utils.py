"""What the benchmarks share: the repository root, a timer, the peak memory of a child process, the environment that
runs another revision's code, markdown tables and the line that says where a benchmark ran."""

from __future__ import annotations

import os
import platform
import re
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

REPO = Path(__file__).resolve().parents[1]
T = TypeVar("T")


def timed(fn: Callable[..., T], *args: object, repeats: int = 1, **kwargs: object) -> tuple[float, T]:
    """The median wall seconds of `repeats` calls `fn(*args, **kwargs)`, and the last call's result."""
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn(*args, **kwargs)
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


def peak_rss_gib() -> float:
    """This process's peak resident memory in GiB (`VmHWM`), for a child that reports its own.

    Not `ru_maxrss`: it survives exec, so a child would report at least its parent's size at the fork."""
    status = Path("/proc/self/status").read_text()
    return int(re.search(r"VmHWM:\s+(\d+)", status).group(1)) / 2**20


@dataclass
class Finished:
    """A command that `run_measured` ran to its end."""

    returncode: int
    peak_rss_mb: float  # `ru_maxrss` of the process and of the children it waited for
    wall_s: float


def run_measured(command: Sequence[str], poll: Callable[[int], None] | None = None, **popen) -> Finished:
    """Run `command` in a fresh process (`popen`: `subprocess.Popen` arguments): its peak RSS is `ru_maxrss` from
    `os.wait4` on it (it and any children it waited for, nothing else), its time the wall clock around it.
    `poll(pid)` is called every 50 ms while it runs."""
    start = time.perf_counter()
    child = subprocess.Popen(command, **popen)
    while True:
        pid, status, usage = os.wait4(child.pid, os.WNOHANG)
        if pid:
            break
        if poll is not None:
            poll(child.pid)
        time.sleep(0.05)
    wall = time.perf_counter() - start
    child.returncode = os.waitstatus_to_exitcode(status)
    return Finished(child.returncode, usage.ru_maxrss / 1024, wall)  # Linux: KiB


def source_env(spec: str | None, repo: Path, into: Path, env: dict[str, str]) -> tuple[dict[str, str], str]:
    """The child environment that runs `spec`'s code, and its name: None, the working tree (the installed package);
    a folder holding `src/cinedub_diffusers`, that `src`; else a git revision, `git archive`d into `into`."""
    if spec is None:
        rev = subprocess.run(["git", "-C", str(repo), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "src"], capture_output=True, text=True)
        return env, f"working tree at {rev.stdout.strip()}{', src/ with local changes' if dirty.stdout.strip() else ''}"
    if (Path(spec) / "src" / "cinedub_diffusers").is_dir():
        return {**env, "PYTHONPATH": str(Path(spec).resolve() / "src")}, f"folder {spec}"
    archive = subprocess.run(["git", "-C", str(repo), "archive", spec], check=True, capture_output=True).stdout
    into.mkdir(parents=True)
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    sha = subprocess.run(["git", "-C", str(repo), "rev-parse", "--short", spec], capture_output=True, text=True)
    return {**env, "PYTHONPATH": str(into / "src")}, f"revision {spec} = {sha.stdout.strip()}"


def script(name: str, *argv: str) -> float:
    """Run `training/<name>.py` in a subprocess (failing loudly); returns its wall time in seconds."""
    seconds, done = timed(
        subprocess.run, [sys.executable, str(REPO / "training" / f"{name}.py"), *argv], capture_output=True, text=True
    )
    if done.returncode:
        raise RuntimeError(f"{name}.py failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
    return seconds


def markdown_table(columns: Sequence[str], rows: Iterable[Sequence[object]], align: str = "") -> str:
    """A markdown table; `align` gives a letter per column, `l` (the default) or `r` (`---:`)."""

    def line(cells: Sequence[object]) -> str:
        return "| " + " | ".join(str(cell) for cell in cells) + " |"

    rule = "|" + "|".join("---:" if a == "r" else "---" for a in align.ljust(len(columns), "l")) + "|"
    return "\n".join([line(columns), rule, *map(line, rows)])


def machine() -> str:
    """Where a benchmark runs: host, processor, CPUs and load average, and torch's threads where torch is loaded."""
    line = f"{platform.node()}, {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs"
    line += f", load {os.getloadavg()[0]:.1f}"
    if "torch" in sys.modules:
        line += f", {sys.modules['torch'].get_num_threads()} torch threads"
    return line
