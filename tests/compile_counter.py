"""Counting the backend compilations a block of code causes (tests of first-call cost)."""

import jax


class _CompileCounter:
    """Backend compilations, from JAX's monitoring events (one listener per process,
    counting only inside ``with``)."""

    def __init__(self):
        self.count, self.active = 0, False
        jax.monitoring.register_event_duration_secs_listener(self._event)

    def _event(self, name, _duration, **_kwargs):
        if self.active and name == "/jax/core/compile/backend_compile_duration":
            self.count += 1

    def __enter__(self):
        self.count, self.active = 0, True
        return self

    def __exit__(self, *exc):
        self.active = False


COMPILES = _CompileCounter()
