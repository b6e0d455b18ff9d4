"""Where JAX start-up time goes: tracing, lowering, compiling and persistent-cache loads.

`CompileLog` listens to JAX's own monitoring events while it is open, so a caller can see
how many XLA programs a call compiled (or loaded from the persistent compilation cache)
and how long each stage took, without changing the code measured.
"""

from __future__ import annotations

import collections

import jax

_STAGES = {
    "/jax/core/compile/jaxpr_trace_duration": "trace",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
    "/jax/core/compile/backend_compile_duration": "compile",
    "/jax/compilation_cache/cache_retrieval_time_sec": "cache_load",
}


class CompileLog:
    """A context manager counting and timing JAX's compilation stages while open.

    Attributes (after or during the block):
      seconds: stage ("trace", "lower", "compile", "cache_load") -> total seconds.
      counts: stage -> number of events; counts["compile"] is the number of XLA programs
        compiled (a persistent-cache hit is a "cache_load", not a "compile").
    """

    def __init__(self) -> None:
        self.seconds: dict[str, float] = collections.defaultdict(float)
        self.counts: dict[str, int] = collections.defaultdict(int)

    def _listen(self, event: str, duration: float, **_) -> None:
        stage = _STAGES.get(event)
        if stage is not None:
            self.seconds[stage] += duration
            self.counts[stage] += 1

    def __enter__(self) -> "CompileLog":
        jax.monitoring.register_event_duration_secs_listener(self._listen)
        return self

    def __exit__(self, *exc) -> None:
        jax.monitoring.unregister_event_duration_listener(self._listen)
