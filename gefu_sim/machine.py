"""What this machine lets the process use, and the line that says which machine a timing came from."""

from __future__ import annotations

import os
import platform
from pathlib import Path


def usable_cores() -> int:
    """The cores this process may run on: its CPU affinity, not os.cpu_count(), which counts
    cores a container or taskset withholds."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _cpuinfo() -> str:
    try:
        return Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""


def cpu_has_bf16_matmul() -> bool:
    """AMX-bf16 or AVX512-bf16: where bf16 autocast speeds up convolutions on the CPU."""
    flags = _cpuinfo()
    return "amx_bf16" in flags or "avx512_bf16" in flags


def cpu_model() -> str:
    """The CPU's model name ("AMD EPYC", "Intel(R) Xeon(R) ..."), or the architecture where the
    OS does not say."""
    for line in _cpuinfo().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def machine_facts() -> dict:
    """What sets this machine's speed, as data: the benchmarks' JSON records it, `machine_line`
    says it in one line."""
    return {"arch": platform.machine(), "cpu": cpu_model(), "cores": usable_cores(),
            "bf16_matmul": cpu_has_bf16_matmul(), "python": platform.python_version()}


def machine_line() -> str:
    """One line naming what sets this machine's speed: the same 2-core budget is ~2.2× apart
    between a CPU with bf16 matmul (models train in bf16) and one without (fp32; README, Results)."""
    m = machine_facts()
    bf16 = "bf16 matmul (AMX/AVX512-bf16)" if m["bf16_matmul"] else "no bf16 matmul (models train in fp32)"
    return f"{m['arch']} {m['cpu']}, {m['cores']} cores, {bf16}, Python {m['python']}"
