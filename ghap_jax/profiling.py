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
      counts: stage -> number of events. JAX times a persistent-cache hit inside its
        "compile" stage, so counts["compile"] is the number of programs compiled or loaded;
        `compiled` and `compile_seconds` leave the loads out.
    """

    def __init__(self) -> None:
        self.seconds: dict[str, float] = collections.defaultdict(float)
        self.counts: dict[str, int] = collections.defaultdict(int)

    def _listen(self, event: str, duration: float, **_) -> None:
        stage = _STAGES.get(event)
        if stage is not None:
            self.seconds[stage] += duration
            self.counts[stage] += 1

    @property
    def compiled(self) -> int:
        """XLA programs compiled (not loaded from the persistent cache)."""
        return self.counts["compile"] - self.counts["cache_load"]

    @property
    def compile_seconds(self) -> float:
        """Seconds spent compiling, persistent-cache loads left out."""
        return self.seconds["compile"] - self.seconds["cache_load"]

    def __enter__(self) -> "CompileLog":
        jax.monitoring.register_event_duration_secs_listener(self._listen)
        return self

    def __exit__(self, *exc) -> None:
        _unregister(self._listen)


def _unregister(callback) -> None:
    # Public from jax 0.4.38 on; the floor (0.4.36) has only the private spelling.
    unregister = getattr(jax.monitoring, "unregister_event_duration_listener", None)
    if unregister is None:
        from jax._src import monitoring

        unregister = monitoring._unregister_event_duration_listener_by_callback
    unregister(callback)
