"""What a command's report shares with the scripts': the machine a number was measured on, and
Markdown tables."""

from __future__ import annotations

import os
import platform

import jax


def machine() -> dict:
    dev = jax.devices()[0]
    return {
        "platform": dev.platform,
        "device": getattr(dev, "device_kind", str(dev)),
        "num_devices": jax.device_count(),
        "cpu_count": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "jax": jax.__version__,
        "python": platform.python_version(),
    }


def print_table(rows: list[dict], columns: list[tuple[str, str]]) -> None:
    """Markdown table: columns are (key, header); floats get thousands separators."""

    def fmt(v):
        if isinstance(v, float):
            return f"{v:,.0f}" if abs(v) >= 100 else f"{v:.3g}"
        return str(v)

    print("| " + " | ".join(h for _, h in columns) + " |")
    print("|" + "|".join("---" for _ in columns) + "|")
    for r in rows:
        print("| " + " | ".join(fmt(r[k]) for k, _ in columns) + " |")
