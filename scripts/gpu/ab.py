"""Old code against new on one GPU machine, alternately: each case run as a subprocess with the
code of `.device/old` (a `git archive` of the old commit: grass_sim, bags, scripts/gpu) and of
the working tree, ROUNDS times (default 2), one JSON line per run. GPU hosts differ from call to
call by up to 2x in their Python, so only rows of one call compare. Cases (arguments, default
all): replay_demo, fleet, default (`grass-sim bench` rows), paper (`paper_gpu.py`'s resident row).
"""
import json
import os
import subprocess
import sys

ROOT = os.getcwd()
CODE = {'old': os.path.join(ROOT, '.device', 'old'), 'new': ROOT}
DEVICE = os.environ.get('ABDEV', 'cuda')       # cpu: a smoke test of this script
BENCH = ['python3', '-m', 'grass_sim.apps.cli', 'bench', '--device', DEVICE, '--json',
         *(['--quick'] if os.environ.get('ABQUICK') else []), '--scenario']
CASES = {'replay_demo': BENCH + ['replay_demo'], 'fleet': BENCH + ['fleet'],
         'default': BENCH + ['default'], 'paper': ['python3', 'scripts/gpu/paper_gpu.py']}
KEYS = ('name', 'ms_per_step_median', 'ms_per_step_p99', 'realtime_factor', 'matches_host')


def run(variant: str, case: str) -> None:
    here = CODE[variant]
    env = dict(os.environ, PYTHONPATH=f'/tmp:/tmp/site:{here}')
    out = subprocess.run(CASES[case], cwd=here, env=env, capture_output=True, text=True,
                         timeout=float(os.environ.get('ABTO', '150')))
    text = out.stdout
    rows = []
    if case == 'paper':
        rows = [json.loads(line) for line in text.splitlines() if line.startswith('{')]
    elif '{' in text:
        rows = json.loads(text[text.index('{'):])['scenarios']
    for row in rows:
        print(json.dumps({'code': variant, **{k: row[k] for k in KEYS if k in row}}), flush=True)
    if out.returncode:
        print(json.dumps({'code': variant, 'case': case, 'rc': out.returncode,
                          'err': out.stderr[-300:]}), flush=True)


def main(cases: list[str]) -> None:
    for _ in range(int(os.environ.get('ROUNDS', '2'))):
        for case in cases:
            for variant in ('old', 'new'):
                run(variant, case)


if __name__ == '__main__':
    main(sys.argv[1:] or list(CASES))
