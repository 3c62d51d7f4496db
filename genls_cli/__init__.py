"""genls: generalized language Gaussian splatting (Gen-LangSplat) as a command-line toolkit."""

import os

__version__ = "0.1.0"

# OpenMP threads that spin while waiting turn a busy machine (a laptop with other work, a shared
# cluster node) into a 10x slowdown: a spinning thread holds a core its descheduled peer needs.
# Passive waiting costs microseconds per parallel region. Set before torch loads libgomp; an
# explicit OMP_WAIT_POLICY in the environment wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
