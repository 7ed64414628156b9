"""What a result was computed with: the package versions, Python, platform, CPU and torch's kernels.

Runs on one machine and software stack repeat episode for episode (the SFT baseline regenerated
from empty caches has the same weights fingerprint). Across stacks they need not: on
2026-12-17 a fresh machine's install regenerated an SFT baseline whose episodes differ from an
earlier session's (`docs/reproducibility.md`). The recipe's ``summary.json`` and the
evaluation CLI's ``--json`` therefore record :func:`provenance`, and
``benchmarks/paired_compare.py`` says when two evaluations it pairs were made on different stacks.

The CPU matters even with identical packages: torch dispatches its CPU kernels by the vector
instruction set it finds (``torch.backends.cpu.get_cpu_capability()``: ``AVX2``, ``AVX512``, ...),
and the SFT baseline trained from the same demos with ``ATEN_CPU_CAPABILITY=default`` has other
weights than with ``AVX2`` on the same machine (`docs/reproducibility.md`). The record
therefore keeps that capability and torch's intra-op thread count beside the CPU model.
"""
from __future__ import annotations

import platform
from importlib import metadata

import torch

__all__ = ["PACKAGES", "provenance", "provenance_differences"]

#: the distributions whose versions decide the numbers: the model, the data path and the simulator
PACKAGES = ("torch", "torchrl", "tensordict", "mani_skill", "sapien", "gymnasium", "numpy", "scipy", "mplib")


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def provenance() -> dict:
    """``{"python", "platform", "cpu", "cpu_capability", "torch_threads", "packages": {name: version}}``.

    ``cpu_capability`` is the instruction set torch's CPU kernels use in this process and
    ``torch_threads`` its intra-op thread count; a package that is not installed has version ``None``.
    """
    packages = {}
    for name in PACKAGES:
        try:
            packages[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            packages[name] = None
    return {"python": platform.python_version(), "platform": platform.platform(), "cpu": _cpu_model(),
            "cpu_capability": torch.backends.cpu.get_cpu_capability(), "torch_threads": torch.get_num_threads(),
            "packages": packages}


_FIELDS = ("python", "platform", "cpu", "cpu_capability", "torch_threads")


def provenance_differences(a: dict | None, b: dict | None) -> list[str]:
    """What differs between two :func:`provenance` records (``"numpy 1.26.4 vs 2.0.0"``, ...).

    An absent record (results written before 2026-12-17) gives ``["no provenance recorded"]``; a
    field of the stack (``cpu_capability``, ...) only one of the two records has is left out, while a
    package only one of them lists is reported, ``None`` on the other side.
    """
    if not a or not b:
        return ["no provenance recorded"]
    # a field one record lacks (cpu_capability / torch_threads, recorded since 2026-12-17 late) is
    # not counted as a difference: the stack it describes is not known to differ
    out = [f"{k} {a[k]} vs {b[k]}" for k in _FIELDS if k in a and k in b and a[k] != b[k]]
    pa, pb = a.get("packages", {}), b.get("packages", {})
    out += [f"{k} {pa.get(k)} vs {pb.get(k)}" for k in sorted(set(pa) | set(pb)) if pa.get(k) != pb.get(k)]
    return out
