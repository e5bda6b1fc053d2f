"""Learning-rate schedule of the paper (section 4.1), scaled to any step count.

The paper warms up from 5e-5 to a 1e-4 peak over the first 500 of 100k steps, then decays by
cosine to 1e-5: i.e. start = peak/2, warm-up = 0.5% of the run, floor = peak/10. We keep that
shape and make the peak and the step count free (small CPU models like a higher peak).
"""

from __future__ import annotations

import math


def paper_lr(step: int, total_steps: int, peak: float, warmup_frac: float = 0.005, min_warmup: int = 10, start_ratio: float = 0.5, floor_ratio: float = 0.1) -> float:
    """Learning rate at `step` (0-based) of a run of `total_steps`: linear warm-up, then cosine."""
    if total_steps < 1 or peak <= 0:
        raise ValueError(f"need total_steps >= 1 and peak > 0, got {total_steps}, {peak}")
    warm = min(total_steps, max(min_warmup, int(round(warmup_frac * total_steps))))
    if step < warm:
        return peak * (start_ratio + (1.0 - start_ratio) * step / warm)
    span = max(1, total_steps - warm)
    progress = min(1.0, (step - warm) / span)
    floor = peak * floor_ratio
    return floor + 0.5 * (peak - floor) * (1.0 + math.cos(math.pi * progress))
