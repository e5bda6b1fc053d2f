"""Test-wide settings: tests use tiny models, so one torch thread is fastest and leaves the other
core to whatever else runs (training jobs, a second test process)."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

torch.set_num_threads(1)
