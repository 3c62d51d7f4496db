"""genls: generalized language Gaussian splatting (Gen-LangSplat) as a command-line toolkit."""

import os

__version__ = "0.1.0"

# OpenMP threads that spin while waiting turn a busy machine (a laptop with other work, a shared
# cluster node) into a 10x slowdown: a spinning thread holds a core its descheduled peer needs.
# Passive waiting costs microseconds per parallel region. Set before torch loads libgomp; an
# explicit OMP_WAIT_POLICY in the environment wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

# numpy asks for transparent huge pages for every large array; where the kernel makes them by
# compacting memory on the first touch (THP "defrag" = madvise, a common default), a fresh
# process's first large arrays fault in several times slower (a 1M-Gaussian field's first 3D
# query: 13.9 s against 12.3 s on a 2-core VM; later queries the same). Read when numpy is
# first imported; an explicit NUMPY_MADVISE_HUGEPAGE wins.
os.environ.setdefault("NUMPY_MADVISE_HUGEPAGE", "0")
