"""The machine a benchmark ran on, in one line for its output and benchmarks/RESULTS.md:
timings from different CPUs do not compare (sessions 1-7 ran on an Intel Xeon with AVX-512,
session 8 on an AMD EPYC with AVX2 only, where our DEM is 1.4-1.6x slower)."""

import os
import platform


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo, and its widest vector extension we use."""
    try:
        info = open("/proc/cpuinfo").read()
    except OSError:
        return platform.processor() or "unknown CPU"
    name = next((line.split(":", 1)[1].strip() for line in info.splitlines() if line.startswith("model name")),
                "unknown CPU")
    isa = "AVX-512" if " avx512f" in info else "AVX2" if " avx2" in info else "no AVX2"
    return f"{name} ({isa})"


def describe() -> str:
    """E.g. 'x86_64, AMD EPYC (AVX2), 2 cores, python 3.11.7'."""
    return f"{platform.machine()}, {cpu_model()}, {os.cpu_count()} cores, python {platform.python_version()}"


if __name__ == "__main__":      # a helper of the benchmarks; run alone, it says what it does
    print(__doc__.split("\n\n")[0].replace("\n", " "))
    print(describe())
