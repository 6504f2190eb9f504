"""Launch helpers for the host step: recorded Warp launches and job queues for CPU threads."""

from __future__ import annotations

from collections import deque
import ctypes

import warp as wp

try:    # Warp's own packing of a CPU launch's argument struct (what every `Launch.launch` redoes)
    from warp._src import context as _warp_context
    from warp._src.context import _build_cpu_args_structs
except ImportError:     # another Warp: launches go through `Launch.launch`
    _build_cpu_args_structs = None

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
        The key of the last inputs list is kept: the shares of a job launch the same list.

        On CPU the record also keeps the kernel's argument struct (`_direct`) and calls the
        kernel with it: `Launch.launch` rebuilds that struct from every argument on each call
        (about 10 us of the 19 us a launch of `deform_blades` costs here, measured), though
        only the leading arguments and the dimension change."""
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
            entry = self._recorded[key] = [cmd, inputs, list(head), dim, _direct(cmd)]
        else:
            cmd, last, direct = entry[0], entry[2], entry[4]
            for i, value in enumerate(head):
                if value is not last[i]:
                    cmd.set_param_at_index(i, value)
                    last[i] = value
                    if direct is not None:
                        setattr(direct, kernel.adj.args[i].label, cmd.params[1 + i])
            if dim != entry[3]:
                cmd.set_dim(dim)
                entry[3] = dim
        direct = entry[4]
        if direct is None or _warp_context.runtime._apic_capture is not None:
            entry[0].launch()
        else:
            entry[0].hooks.forward(ctypes.byref(entry[0].params[0]), ctypes.byref(direct))


def _direct(cmd) -> ctypes.Structure | None:
    """The argument struct of a recorded CPU launch, as `Launch.launch` packs it (Warp's
    `invoke`), for calling its kernel directly; None where the launch must go through
    `Launch.launch` (not a plain CPU forward launch, or a Warp without that packing)."""
    if _build_cpu_args_structs is None or not cmd.device.is_cpu or cmd.adjoint \
            or cmd.block_dim > 1 or getattr(cmd.hooks, 'forward', None) is None:
        return None
    args, _ = _build_cpu_args_structs(cmd.kernel, cmd.hooks, cmd.params, False)
    return args

def drain(jobs: deque) -> None:
    """Run jobs from the left of a deque until none is left (several threads may drain it)."""
    while True:
        try:
            job = jobs.popleft()
        except IndexError:
            return
        job()
