"""The loop's warm-up leaves nothing to compile in the ticks.

A compiled function's first call in a process loads it from numba's cache (milliseconds),
as does a bound kernel's entry point (compiled.calls): both belong before the first exchange
(the blocks' construction and bind, Loop._warmup, the controller's warmup), not in tick 0
or 1. Judged by state, not time: no dispatcher in hil/, drivers/ or firmware_sim/ gains a
compilation during the run (an entry point is one of its dispatcher's compilations).
"""

import sys
from pathlib import Path

import pytest
from numba.core.registry import CPUDispatcher

from hil.experiment.controller import setup_parts
from hil.experiment.setup import load_setup
from hil.loop.core import Loop, LoopConfig

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def compilations() -> dict:
    """Every compiled function of ours by module and name, with the signatures it holds."""
    out = {}
    for name, module in list(sys.modules.items()):
        if name.split(".")[0] in ("hil", "drivers", "firmware_sim"):
            for attr, value in vars(module).items():
                if type(value) is CPUDispatcher:
                    out[f"{name}.{attr}"] = set(value.overloads)
    return out


@pytest.mark.parametrize("example", ["three-part-straight-line.toml",
                                     "friction-observer.toml", "obstacle-avoidance.toml"])
def test_no_compilation_in_the_ticks(example):
    setup = load_setup(EXAMPLES / example)
    parts = setup_parts(setup, 0.05, None)
    loop = Loop(parts, LoopConfig(period_s=setup.period_s, paced=False,
                                  ring_capacity=parts.controller.n_ticks + 2, capture_rows=2))
    try:
        loop.configure()
        before = compilations()
        result = loop.run()
        after = compilations()
    finally:
        loop.close(unlink=True)
    assert result.state == "done", result.fault_detail
    new = {name: sigs - before.get(name, set()) for name, sigs in after.items()}
    assert not {name: sigs for name, sigs in new.items() if sigs}, "compiled in a tick"
