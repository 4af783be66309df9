"""What this machine's CPU can do fast: the one home of the bfloat16 flags that sn.bench reports
and that a bf16-mixed run on a CPU is warned about."""

from __future__ import annotations

# AMX and AVX-512 BF16 multiply bf16 matrices in hardware; without either, bf16 GEMMs are emulated
# in float32 units.
BF16_FLAGS = ("amx_bf16", "avx512_bf16")
SLOW_BF16 = "an order of magnitude longer than a float32 step (docs/results/performance.md measures it)"


def cpu_name_and_bf16_flags() -> dict:
    """The CPU's model name and its bfloat16 flags (/proc/cpuinfo)."""
    name, flags = "unknown", set()
    try:
        for line in open("/proc/cpuinfo"):
            key, _, value = line.partition(":")
            if key.strip() == "model name":
                name = value.strip()
            elif key.strip() == "flags":
                flags = set(value.split())
    except OSError:
        pass
    return {"cpu": name, "cpu_bf16_flags": sorted(flags & set(BF16_FLAGS))}


def slow_bf16_warning(precision: str, device_type: str, cpu: dict) -> str | None:
    """The warning for a bf16-mixed run on a CPU without bfloat16 units (`cpu` as
    cpu_name_and_bf16_flags gives it), or None."""
    if str(precision) != "bf16-mixed" or device_type != "cpu" or cpu["cpu_bf16_flags"]:
        return None
    return (
        f"trainer.precision=bf16-mixed on a CPU without {' or '.join(BF16_FLAGS)} ({cpu['cpu']}): its bfloat16 "
        f"products are emulated, and a step takes {SLOW_BF16}; trainer.precision=32-true is the fast choice here"
    )
