"""What a result was computed with: the package versions, Python, platform and CPU.

Runs on one machine and software stack repeat episode for episode (the SFT baseline regenerated
from empty caches has the same weights fingerprint). Across stacks they need not: on
2026-12-17 a fresh machine's install regenerated an SFT baseline whose episodes differ from an
earlier session's (README, "Reproducing across machines"). The recipe's ``summary.json`` and the
evaluation CLI's ``--json`` therefore record :func:`provenance`, and
``benchmarks/paired_compare.py`` says when two evaluations it pairs were made on different stacks.
"""
from __future__ import annotations

import platform
from importlib import metadata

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
    """``{"python", "platform", "cpu", "packages": {name: version or None}}`` of this process."""
    packages = {}
    for name in PACKAGES:
        try:
            packages[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            packages[name] = None
    return {"python": platform.python_version(), "platform": platform.platform(), "cpu": _cpu_model(),
            "packages": packages}


def provenance_differences(a: dict | None, b: dict | None) -> list[str]:
    """What differs between two :func:`provenance` records (``"numpy 1.26.4 vs 2.0.0"``, ...).

    An absent record (results written before 2026-12-17) gives ``["no provenance recorded"]``.
    """
    if not a or not b:
        return ["no provenance recorded"]
    out = [f"{k} {a.get(k)} vs {b.get(k)}" for k in ("python", "platform", "cpu") if a.get(k) != b.get(k)]
    pa, pb = a.get("packages", {}), b.get("packages", {})
    out += [f"{k} {pa.get(k)} vs {pb.get(k)}" for k in sorted(set(pa) | set(pb)) if pa.get(k) != pb.get(k)]
    return out
