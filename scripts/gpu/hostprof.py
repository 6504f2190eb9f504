"""Where a step's host share goes on a GPU machine: cProfile over steps issued with wait=False
(each then waited for, outside the profile), top functions by own time. Scenes as in
`split.py`: default, pair, paper (arguments; default: default paper)."""
import cProfile
import pstats
import sys

import split  # noqa: I001 (scripts/gpu on sys.path: run from there or with PYTHONPATH)


def profile(label: str, sim, poses_at, steps: int = 300, warmup: int = 20) -> None:
    for k in range(warmup):
        sim.step(poses_at(k), 0.02)
    prof = cProfile.Profile()
    for k in range(warmup, warmup + steps):
        prof.enable()
        sim.step(poses_at(k), 0.02, wait=False)
        prof.disable()
        sim.wait()
    print(f'== {label}: {steps} steps')
    pstats.Stats(prof).sort_stats('tottime').print_stats(22)




def calibrate() -> None:
    """Host cost of the CUDA calls a step makes: a launch of a small kernel, a small pinned
    host-to-device copy, a graph launch (15 small kernels), an event record and wait."""
    import time

    import warp as wp

    @wp.kernel
    def bump(a: wp.array(dtype=wp.float32), n: int):
        i = wp.tid()
        if i < n:
            a[i] = a[i] + 1.0

    d = 'cuda:0'
    a = wp.zeros(1 << 20, dtype=wp.float32, device=d)
    host = wp.zeros(64, dtype=wp.float32, device='cpu', pinned=True)
    small = wp.zeros(64, dtype=wp.float32, device=d)
    wp.launch(bump, dim=1 << 20, inputs=[a, 10], device=d)
    with wp.ScopedCapture(device=d) as cap:
        for _ in range(15):
            wp.launch(bump, dim=1 << 20, inputs=[a, 10], device=d)
    cmd = wp.launch(bump, dim=1 << 20, inputs=[a, 10], device=d, record_cmd=True)
    wp.synchronize_device(d)

    def per_call(fn, n: int = 2000) -> float:
        t = time.perf_counter()
        for _ in range(n):
            fn()
        wp.synchronize_device(d)
        return (time.perf_counter() - t) / n * 1e6
    stream = wp.get_stream(d)
    calls = {
        'wp.launch': lambda: wp.launch(bump, dim=1 << 20, inputs=[a, 10], device=d),
        'recorded launch': cmd.launch,
        'pinned copy': lambda: wp.copy(small, host),
        'graph of 15': lambda: wp.capture_launch(cap.graph),
        'record+sync event': lambda: wp.synchronize_event(stream.record_event()),
        'array slice': lambda: small[0:1]}
    print('calib: ' + ', '.join(f'{k} {per_call(fn, 500):.1f} us' for k, fn in calls.items()))


if __name__ == '__main__':
    if 'calib' in sys.argv:
        calibrate()
    split.split = profile
    split.main([a for a in sys.argv[1:] if a != 'calib'] or ['default', 'paper'])
