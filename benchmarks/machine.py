"""Name the machine a benchmark ran on, for every JSON it prints."""

from __future__ import annotations

import argparse
import os
import platform

from njf_model.allocator import keep_freed_memory


# The vector instruction sets that decide much of torch's CPU speed. The development VM has come as an
# Intel Xeon and as an AMD EPYC (AVX2, no AVX-512) under the same name: speeds compare only within one.
SIMD_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_tile")


def machine() -> dict:
    cpu, flags = platform.processor() or "", set()
    try:
        with open("/proc/cpuinfo") as f:
            lines = f.read().splitlines()
        cpu = next((line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")), cpu)
        flags = set(next((line.split(":", 1)[1].split() for line in lines if line.startswith("flags")), []))
    except OSError:
        pass
    return {"host": platform.node(), "cpu": cpu, "cores": os.cpu_count(),
            "simd": [flag for flag in SIMD_FLAGS if flag in flags], "python": platform.python_version(),
            "system": f"{platform.system()} {platform.release()}"}


def add_allocator_option(parser: argparse.ArgumentParser) -> None:
    """``--system-allocator``, for a benchmark that times what the njf command runs."""
    parser.add_argument("--system-allocator", action="store_true",
                        help="Leave glibc's malloc thresholds alone (njf raises them; njf_model.allocator).")


def apply_allocator_option(args: argparse.Namespace) -> None:
    """Raise glibc's thresholds as the njf command does, unless ``--system-allocator`` was given."""
    if not args.system_allocator:
        keep_freed_memory()

