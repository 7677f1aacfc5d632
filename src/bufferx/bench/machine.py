"""The machine a figure was measured on: every speed figure names the CPU model and instruction set."""
from __future__ import annotations

import platform

import torch

ISA_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16")


def cpu_description() -> str:
    """'<model>; ISA: avx2 fma ...; torch <version>, <n> thread(s)' from /proc/cpuinfo (Linux), else platform."""
    model, flags = platform.processor() or "unknown CPU", set()
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            for line in cpuinfo:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                elif line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    isa = [f for f in ISA_FLAGS if f in flags]
    return f"{model}; ISA: {' '.join(isa) or 'unknown'}; torch {torch.__version__}, {torch.get_num_threads()} thread(s)"
