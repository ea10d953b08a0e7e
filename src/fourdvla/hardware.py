"""What the machine is: the facts every results file records (CPU model and its vector units,
torch's threads and BLAS, the code's commit), and the CPU dtype they imply.

Training numerics differ between CPUs (the kernels' summation order follows the vector units),
so a run is reproducible bit for bit on the same kind of machine only; a results file says which
machine made it. bfloat16 on a CPU without bf16 units (AVX-512 BF16 or AMX) is emulated, up to
about 90x slower than float32 there, so ``cpu_dtype`` picks float32 on such a CPU.
"""

from __future__ import annotations

import functools
import os
import platform
import re
import subprocess
from pathlib import Path

# The vector-unit flags of /proc/cpuinfo that decide a CPU's float speed, bf16 among them.
VECTOR_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")
BF16_FLAGS = ("avx512_bf16", "amx_bf16")
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


@functools.cache
def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; the platform's processor string elsewhere)."""
    info = _cpuinfo()
    found = re.search(r"^model name\s*:\s*(.+)$", info, re.MULTILINE)
    return found.group(1).strip() if found else (platform.processor() or "unknown")


@functools.cache
def cpu_flags() -> tuple[str, ...]:
    """Which of ``VECTOR_FLAGS`` the CPU has."""
    found = re.search(r"^flags\s*:\s*(.+)$", _cpuinfo(), re.MULTILINE)
    flags = set(found.group(1).split()) if found else set()
    return tuple(f for f in VECTOR_FLAGS if f in flags)


def _cpuinfo() -> str:
    path = Path("/proc/cpuinfo")
    return path.read_text() if path.exists() else ""


def cpu_has_bf16() -> bool:
    """True when the CPU computes bfloat16 in hardware (AVX-512 BF16 or AMX)."""
    return any(flag in cpu_flags() for flag in BF16_FLAGS)


def cpu_dtype():
    """The dtype for a model on this CPU: bfloat16 with bf16 units, float32 without (where bf16
    is emulated and far slower)."""
    import torch  # kept out of import time: `fourdvla --help` must not load torch

    return torch.bfloat16 if cpu_has_bf16() else torch.float32


def runtime_dtype(stored, device=None):
    """The dtype to run weights stored as ``stored`` on ``device`` (None: the CPU): the stored
    one, except half precision on a CPU without bf16 units, which runs in float32 (emulated
    bf16 there is up to ~90x slower; float16 on a CPU is slower still)."""
    import torch  # kept out of import time, as above

    on_cpu = device is None or torch.device(device).type == "cpu"
    if on_cpu and stored in (torch.bfloat16, torch.float16) and not cpu_has_bf16():
        return torch.float32
    return stored


def resolve_dtype(name: str, device: str = "cpu"):
    """A dtype by name (``float32``, ``bfloat16``, ``float16``), or ``auto``: bfloat16 on a GPU
    that has it, ``cpu_dtype()`` on a CPU."""
    import torch  # kept out of import time, as above

    if name != "auto":
        dtypes = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
        if name not in dtypes:
            raise ValueError(f"dtype: unknown {name!r}; choose from auto, {', '.join(dtypes)}")
        return dtypes[name]
    if str(device).startswith("cuda"):
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return cpu_dtype()


@functools.cache
def code_version() -> str:
    """The checkout's commit (with ``+changes`` when the tree differs from it), or "unknown"
    outside a git checkout."""
    root = Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10
        )
        if commit.returncode:
            return "unknown"
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "--", "src"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    return commit.stdout.strip() + ("+changes" if dirty.stdout.strip() else "")


def _blas(torch) -> str:
    """torch's BLAS library, from its build configuration (``BLAS_INFO``)."""
    found = re.search(r"BLAS_INFO=(\w+)", torch.__config__.show())
    return found.group(1) if found else "unknown"


def machine_facts() -> dict:
    """What a results file records of the machine that made it."""
    import torch  # kept out of import time, as above

    return {
        "platform": platform.platform(),
        "cpu_model": cpu_model(),
        "cpu_flags": list(cpu_flags()),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "blas": _blas(torch),
        "thread_variables": {k: os.environ[k] for k in THREAD_VARIABLES if k in os.environ},
        "cpu_dtype": str(cpu_dtype()).removeprefix("torch."),
        "code": code_version(),
    }
