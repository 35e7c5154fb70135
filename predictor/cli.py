"""What the predictor CLIs share: the click command class that turns bad input (PredictorError and synthtraj's
errors) into one line `error: …` and exit code 2 (like synthtraj's CLI), device/precision choice, progress."""

from __future__ import annotations

import sys
import time

import torch

from predictor.errors import PredictorError
from predictor.guards import available_cpus, cap_to_cpus
from synthtraj.clierrors import Command

__all__ = ["Command", "PredictorError", "Progress", "pick_device", "set_threads", "use_bf16"]


def pick_device(name: str) -> torch.device:
    """`auto` -> cuda when available, else cpu; PredictorError for a device this machine lacks or one the
    predictor does not run on (only cpu and cuda[:N])."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError, TypeError) as e:
        why = str(e).splitlines()[0] if str(e) else "not a device"
        raise PredictorError(f"--device {name}: {why}") from None
    if device.type not in ("cpu", "cuda"):
        raise PredictorError(f"--device {name}: the predictor runs on auto, cpu or cuda[:N]")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise PredictorError(f"--device {name}: CUDA is not available on this machine")
    if device.type == "cuda" and device.index is not None and device.index >= torch.cuda.device_count():
        raise PredictorError(f"--device {name}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return device


def cpu_has_amx() -> bool:
    """True on CPUs with AMX tiles (bf16 matmuls several times faster than fp32)."""
    try:
        with open("/proc/cpuinfo") as f:
            return " amx_bf16" in f.read()
    except OSError:
        return False


def use_bf16(precision: str, device: torch.device) -> bool:
    """`auto`: bf16 autocast where the hardware runs it fast (CUDA with bf16, CPU with AMX); else fp32."""
    if precision == "bf16":
        return True
    if precision == "fp32":
        return False
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return device.type == "cpu" and cpu_has_amx()


def set_threads(threads: int | None, local_world: int = 1) -> None:
    """Torch intra-op threads: given (at most the CPUs available, with a note when capped), or the CPUs
    available shared among the processes of this machine."""
    n = cap_to_cpus(threads, "--threads") if threads else max(1, available_cpus() // max(1, local_world))
    torch.set_num_threads(n)


class Progress:
    """A one-line progress report on stderr: redrawn in place on a terminal, every 10 % otherwise."""

    def __init__(self, total: int, label: str, enabled: bool = True):
        self.total, self.label, self.enabled = max(total, 1), label, enabled
        self.tty = sys.stderr.isatty()
        self.start = time.perf_counter()
        self.every = 1 if self.tty else max(1, self.total // 10)

    def update(self, done: int, text: str = "") -> None:
        if not self.enabled or (done % self.every and done != self.total):
            return
        dt = time.perf_counter() - self.start
        bar = "#" * int(20 * done / self.total)
        line = f"{self.label} [{bar:<20}] {done}/{self.total} {text} {dt:.0f}s"
        if self.tty:
            sys.stderr.write("\r" + line + ("\n" if done >= self.total else ""))
        else:
            sys.stderr.write(line + "\n")
        sys.stderr.flush()
        self.open = self.tty and done < self.total

    def close(self) -> None:
        """End a bar left mid-line (a run stopped early), so the next output starts on a line of its own."""
        if getattr(self, "open", False):
            sys.stderr.write("\n")
            sys.stderr.flush()
            self.open = False


def note(text: str, enabled: bool = True) -> None:
    """A status line on stderr at once (loading, fitting): a long step is never silent."""
    if enabled:
        sys.stderr.write(text + "\n")
        sys.stderr.flush()
