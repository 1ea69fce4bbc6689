"""One BLAS thread: set before numpy is first imported (imported first by `agent/__init__.py`).

Why: the control loop multiplies small matrices (the MPC's plan, the filter's rows). With its
default of one thread per core, OpenBLAS hands each product to a second thread that spins
waiting for work; on a 2-core companion computer that thread takes CPU from the loop and the
other drones' processes (real-time priority is inherited), and the hand-off makes a 2 us
product cost 10 us. A user who wants threaded BLAS for something else can still set the
variables before starting the agent.
"""

from __future__ import annotations

import os

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")
