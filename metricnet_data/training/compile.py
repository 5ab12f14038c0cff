"""``train.cpu_compile``: the CPU training step's network compiled by ``torch.compile`` (TorchInductor's C++
backend), with a clean fallback to eager where it cannot run.

What is compiled is the network of the training forward only: MetricNet's whole forward, a policy's context encoder
and its 1-D U-Net (the random draws of the policy's loss, made from the run's generator, stay eager, so a resumed
run draws the same). The test split, the EMA copy and inference keep the eager modules. Every training batch has
the recipe's ``batch_size`` (an epoch drops its incomplete last batch), so one static-shape graph serves the whole
run (``dynamic=False``). Inductor fuses the elementwise tails (normalisation, activations, dropout) and their
backward; its dropout masks come from torch's global generator, seeded and checkpointed like eager dropout, so the
same command and seed give the same checkpoint bytes, but not the bytes of an eager run.

The compile happens at the first step and counts against the run (tens of seconds to minutes on 2 cores, less when
Inductor's on-disk cache already holds the graphs). Where no C++ compiler is found, where dynamo does not run on
this Python, or where the compile fails, the run says so in one line and trains eagerly.
"""

from __future__ import annotations

import subprocess
import time
from typing import Callable

import torch

def cpu_compile_unavailable() -> str | None:
    """Why ``torch.compile`` cannot run on this machine's CPU (a sentence), or None where it can."""
    try:
        import torch._dynamo
        from torch._inductor import cpp_builder
    except Exception as e:  # noqa: BLE001 - any import failure means no compiler stack
        return f"torch.compile is not importable ({type(e).__name__})"
    if not torch._dynamo.is_dynamo_supported():
        return "torch.compile does not support this Python"
    try:
        cpp_builder.get_cpp_compiler()
    except Exception:  # noqa: BLE001 - inductor's own search raises its own error types
        return "no C++ compiler was found (Inductor needs g++ or clang++; set CXX to one)"
    return None


def _compile_errors() -> tuple[type, ...]:
    import torch._dynamo.exc as dexc

    errs: list[type] = [dexc.TorchDynamoException]
    try:
        from torch._inductor import exc as iexc

        errs += [c for c in vars(iexc).values() if isinstance(c, type) and issubclass(c, Exception)]
    except ImportError:
        pass
    return tuple(errs)


class CompiledTraining:
    """The network a training step runs through: ``net`` (compiled, or ``model`` itself) and ``undo()``, which puts
    every module back to eager. ``compile_seconds``: the wall time of the first step (the compile included)."""

    def __init__(self, model, mode: str, kind_training):
        self.model = model
        self.mode = None if mode == "default" else mode  # torch.compile's own default mode
        self.compile_seconds: float | None = None
        self.started = False  # the first step (which compiles) has run
        self._restore: list[Callable[[], None]] = []
        self.net = kind_training.compile_for_training(model, dict(mode=self.mode, dynamic=False), self._restore)

    def undo(self) -> None:
        for f in self._restore:
            f()
        self._restore.clear()
        self.net = self.model


def compiled_training(model, kind_training, mode: str, say: Callable[[str], None]) -> CompiledTraining | None:
    """The compiled training network for ``train.cpu_compile: mode``, or None (eager) with a note where it cannot
    run."""
    why = cpu_compile_unavailable()
    if why is not None:
        say(f"note: train.cpu_compile is {mode}, but {why}: training eagerly")
        return None
    import warnings

    # Inductor's remark on kernels that read the cached float16 features next to bf16 autocast values: expected here
    warnings.filterwarnings("ignore", message="bf16 and fp16 are mixed in the scheduler node")
    return CompiledTraining(model, mode, kind_training)


def first_step(comp: CompiledTraining, step: Callable[[object], object], say: Callable[[str], None],
               generators: tuple = ()):
    """Runs ``step(net)`` (the forward and backward of one batch) for the first time through the compiled network,
    when Inductor compiles the forward and then the backward; on a compile failure it says so, puts the modules
    back to eager and runs ``step`` eagerly (its gradients set anew). The eager retry starts from the state the
    failed attempt found: torch's global generator, ``generators`` (the run's own) and the model's buffers are
    put back, so the run draws what an eager run draws and a resumed run repeats it. Returns step's result."""
    comp.started = True
    rng = torch.get_rng_state()
    gens = [(g, g.get_state()) for g in generators]
    bufs = [(b, b.detach().clone()) for b in comp.model.buffers()]
    t0 = time.perf_counter()
    try:
        out = step(comp.net)
    except (*_compile_errors(), RuntimeError, OSError, subprocess.CalledProcessError) as e:
        first = str(e).strip().splitlines()[0][:200] if str(e).strip() else ""
        say(f"note: train.cpu_compile: torch.compile failed ({type(e).__name__}: {first}); training eagerly")
        comp.undo()
        torch.set_rng_state(rng)
        for g, s in gens:
            g.set_state(s)
        with torch.no_grad():
            for b, saved in bufs:
                b.copy_(saved)
        return step(comp.net)
    comp.compile_seconds = time.perf_counter() - t0
    say(f"train.cpu_compile: the first step, compiling the training network, took {comp.compile_seconds:.1f} s")
    return out
