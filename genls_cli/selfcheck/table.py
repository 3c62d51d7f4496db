"""What the self-check records: one PASS/FAIL/SKIP line per check, timings, and the JSON document."""

from __future__ import annotations

import statistics
import sys
import time
import traceback
from pathlib import Path


def log(msg: str = "") -> None:
    """Progress and check lines go to stderr; the table goes to stdout."""
    print(msg, file=sys.stderr, flush=True)


class Skip(Exception):
    """A check that does not apply here (no GPU, gsplat missing, ...); the message says why."""


class Report:
    def __init__(self):
        self.checks: list[dict] = []

    def check(self, name: str, fn, *args) -> bool:
        """Run ``fn(*args)``: PASS with its return value as detail, SKIP on :class:`Skip`, FAIL on an
        assertion or any other exception (one crashing check must not stop the others)."""
        t0 = time.perf_counter()
        try:
            detail, status = fn(*args) or "", "PASS"
        except Skip as e:
            detail, status = str(e), "SKIP"
        except AssertionError as e:
            detail, status = str(e) or "assertion failed", "FAIL"
        except Exception as e:
            frames = traceback.extract_tb(e.__traceback__)
            where = f" at {Path(frames[-1].filename).name}:{frames[-1].lineno}" if frames else ""
            first = str(e).strip().splitlines()[0] if str(e).strip() else ""
            detail, status = f"{type(e).__name__}: {first}{where}", "FAIL"
        self.add(name, status, detail, time.perf_counter() - t0)
        return status == "PASS"

    def add(self, name: str, status: str, detail: str = "", seconds: float = 0.0) -> None:
        self.checks.append({"name": name, "status": status, "detail": detail, "seconds": round(seconds, 2)})
        log(f"{status} {name} [{seconds:.1f}s]{' ' + detail if detail else ''}")

    def counts(self) -> dict[str, int]:
        return {s: sum(c["status"] == s for c in self.checks) for s in ("PASS", "FAIL", "SKIP")}

    def failed(self) -> list[dict]:
        return [c for c in self.checks if c["status"] == "FAIL"]


def time_ms(fn, cuda: bool, warmup: int, reps: int, budget_s: float) -> tuple[float, int]:
    """(median milliseconds, runs) of ``fn`` after ``warmup`` calls: CUDA events around each call on the
    GPU (synchronised), wall clock on the CPU; stops early once ``budget_s`` seconds are spent."""
    import torch

    for _ in range(warmup):
        fn()
    if cuda:
        torch.cuda.synchronize()
    times, start = [], time.perf_counter()
    for _ in range(max(1, reps)):
        if cuda:
            e0, e1 = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            e0.record()
            fn()
            e1.record()
            e1.synchronize()
            times.append(e0.elapsed_time(e1))
        else:
            t0 = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t0) * 1e3)
        if time.perf_counter() - start > budget_s:
            break
    return statistics.median(times), len(times)
