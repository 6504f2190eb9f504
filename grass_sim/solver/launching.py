"""Launch helpers for the host step: recorded Warp launches and job queues for CPU threads."""

from __future__ import annotations

from collections import deque

import warp as wp

RECORDED_LAUNCHES = 256
"""Recorded launches kept by default; more are dropped and re-recorded."""


class RecordedLaunches:
    """Warp launches recorded once and replayed with new leading arguments and dimension."""

    def __init__(self, device: str, limit: int = RECORDED_LAUNCHES) -> None:
        """Launches on `device`; at most `limit` records are kept."""
        self.device = device
        self.limit = limit
        self._recorded: dict[tuple, tuple] = {}
        self._last_inputs: tuple[list, tuple] | None = None
        """(inputs, their key) of the last launch."""

    def launch(self, kernel, slot: str, dim: int, head: list, inputs: list) -> None:
        """`wp.launch(kernel, dim, head + inputs)` from a recorded launch: packing a kernel's
        arguments is Python work under the GIL on every launch, updating only the changed ones
        much less. One record per kernel, slot (so threads never share one) and inputs;
        arrays and struct instances count by identity, so build a struct once and reuse it.
        The key of the last inputs list is kept: the shares of a job launch the same list."""
        last = self._last_inputs            # one read: another thread may replace it
        if last is not None and last[0] is inputs:
            inputs_key = last[1]
        else:
            inputs_key = tuple(id(x) if isinstance(x, wp.array) else x for x in inputs)
            self._last_inputs = (inputs, inputs_key)
        key = (kernel.key, slot, inputs_key)
        entry = self._recorded.get(key)
        if entry is None:
            if len(self._recorded) > self.limit:
                self._recorded.clear()
            cmd = wp.launch(kernel, dim=dim, inputs=head + inputs, device=self.device,
                            record_cmd=True)
            # The inputs stay referenced, so no array in the key is freed and its id reused.
            self._recorded[key] = (cmd, inputs, list(head))
        else:
            cmd, last = entry[0], entry[2]
            for i, value in enumerate(head):
                if value is not last[i]:
                    cmd.set_param_at_index(i, value)
                    last[i] = value
            cmd.set_dim(dim)
        cmd.launch()


def drain(jobs: deque) -> None:
    """Run jobs from the left of a deque until none is left (several threads may drain it)."""
    while True:
        try:
            job = jobs.popleft()
        except IndexError:
            return
        job()
