"""Machine and version lines for the headers of committed benchmark results (one place for all)."""

from __future__ import annotations

import os
import platform
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import torch


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_description(device: torch.device | str, load_at_start: float | None = None) -> str:
    """GPU name, memory and SMs (on CUDA), then the CPU, its cores and torch's thread count.

    On CPU the 1-minute load average is appended (and ``load_at_start`` if given): on shared machines
    other jobs' load shows up in CPU timings, so a result says how busy the machine was.
    """
    device = torch.device(device)
    text = f"CPU {cpu_name()}, {os.cpu_count()} logical cores visible, torch intra-op threads {torch.get_num_threads()}"
    if device.type == "cpu" and hasattr(os, "getloadavg"):
        start = f"{load_at_start:.1f} at the start, " if load_at_start is not None else ""
        text += f", 1-min load average {start}{os.getloadavg()[0]:.1f} at the end"
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        text = f"GPU {props.name} ({props.total_memory / 2**30:.0f} GiB, {props.multi_processor_count} SMs); " + text
    return text


def versions(*extra: str) -> str:
    """'python X, torch Y, warp Z, warpdrr W' plus each package in ``extra`` (or why it has none)."""
    import warp

    import warpdrr

    parts = [f"python {platform.python_version()}", f"torch {torch.__version__}", f"warp {warp.config.version}",
             f"warpdrr {warpdrr.__version__}"]
    for package in extra:
        try:
            parts.append(f"{package} {version(package)}")
        except PackageNotFoundError:  # not installed as a distribution (e.g. carried on PYTHONPATH)
            try:
                module = __import__(package)
                parts.append(f"{package} {getattr(module, '__version__', '(version unknown)')}")
            except ImportError:
                parts.append(f"{package} not importable")
    return ", ".join(parts)
