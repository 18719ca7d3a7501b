"""Where the test suite's time goes: each test's CPU (its process and the programs it waited
for) and wall time, its fixtures' setup included, summed by file.

    python launch/benchmarks/benchmark_tests.py                 # the whole suite, as `make test`
    python launch/benchmarks/benchmark_tests.py --workers 0 -- tests/test_core.py

It runs pytest with this module as a plugin (`-p benchmark_tests`), which appends one JSON
line a test to `--output` (a folder, one file per pytest-xdist worker), then prints the
files by CPU, the slowest tests, and the tests whose wall time exceeds their CPU by more
than `--gap` seconds (waiting: a lock, a sleep, a process whose CPU pytest never waited
for, such as Ray's or a multiprocessing pool's workers, or a machine shared with other
work). CPU is `getrusage` of the test process plus that of the children it waited for
(`subprocess.run`), so a test that starts programs it does not wait for reads low. The last
line printed is `cpu_seconds: X wall_seconds: Y` (summed over tests).
"""

import collections
import json
import os
import resource
import subprocess
import sys
import time

import pytest

_OUTPUT_ENV = 'CPQ_ACME_TEST_CPU_DIR'


def _cpu_seconds():
  own = resource.getrusage(resource.RUSAGE_SELF)
  children = resource.getrusage(resource.RUSAGE_CHILDREN)
  return own.ru_utime + own.ru_stime, children.ru_utime + children.ru_stime


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
  """The plugin's hook: one JSON line per test."""
  own0, children0 = _cpu_seconds()
  start = time.time()
  yield
  own1, children1 = _cpu_seconds()
  folder = os.environ.get(_OUTPUT_ENV)
  if not folder:
    return
  worker = os.environ.get('PYTEST_XDIST_WORKER', 'main')
  with open(os.path.join(folder, f'cpu_{worker}.jsonl'), 'a') as f:
    f.write(json.dumps(dict(test=item.nodeid, own=own1 - own0, children=children1 - children0,
                            wall=time.time() - start)) + '\n')


def _cpu(row):
  return row['own'] + row['children']


def read_rows(folder):
  """Every test's row written into `folder` (all workers)."""
  rows = []
  for name in sorted(os.listdir(folder)):
    if name.startswith('cpu_') and name.endswith('.jsonl'):
      with open(os.path.join(folder, name)) as f:
        rows.extend(json.loads(line) for line in f if line.strip())
  return rows


def by_file(rows):
  """[(file, cpu, wall, tests)], most CPU first."""
  sums = collections.defaultdict(lambda: [0.0, 0.0, 0])
  for row in rows:
    entry = sums[row['test'].split('::')[0]]
    entry[0] += _cpu(row)
    entry[1] += row['wall']
    entry[2] += 1
  return sorted(((f, c, w, n) for f, (c, w, n) in sums.items()), key=lambda r: -r[1])


def waits(rows, gap):
  """[(wall - cpu, test)] of the tests that waited more than `gap` seconds, longest first."""
  found = [(r['wall'] - _cpu(r), r['test']) for r in rows]
  return sorted([w for w in found if w[0] > gap], reverse=True)


def report(rows, top=15, gap=5.0):
  lines = [f'{"cpu s":>8} {"wall s":>8} {"tests":>5}  file']
  lines += [f'{c:8.1f} {w:8.1f} {n:5d}  {f}' for f, c, w, n in by_file(rows)]
  lines.append(f'slowest {top} tests by CPU (own + waited-for children):')
  for row in sorted(rows, key=lambda r: -_cpu(r))[:top]:
    lines.append(f'{_cpu(row):8.1f} {row["wall"]:8.1f}  {row["test"]}')
  waited = waits(rows, gap)
  lines.append(f'tests whose wall time exceeds their CPU by over {gap:g} s: {len(waited)}')
  lines += [f'{g:8.1f}  {test}' for g, test in waited]
  cpu = sum(_cpu(r) for r in rows)
  lines.append(f'cpu_seconds: {cpu:.1f} wall_seconds: {sum(r["wall"] for r in rows):.1f}')
  return '\n'.join(lines)


def main(argv):
  from absl import flags
  output, workers, gap = flags.FLAGS.output, flags.FLAGS.workers, flags.FLAGS.gap
  if workers < 0:
    raise SystemExit('error: --workers must be >= 0')
  os.makedirs(output, exist_ok=True)
  if read_rows(output):
    raise SystemExit(f'error: {output} already holds a measurement; give another --output')
  targets = argv[1:] or ['tests']
  command = [sys.executable, '-m', 'pytest', '-q', '-p', 'benchmark_tests', *(
      ['-n', str(workers), '--dist', 'loadgroup'] if workers else []), *targets]
  env = dict(os.environ, **{_OUTPUT_ENV: os.path.abspath(output)})
  env['PYTHONPATH'] = os.pathsep.join(
      [os.path.dirname(os.path.abspath(__file__))] +
      [p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p])
  start = time.time()
  proc = subprocess.run(command, env=env)
  print(f'pytest exited {proc.returncode} after {time.time() - start:.1f} s')
  rows = read_rows(output)
  if not rows:
    raise SystemExit('error: pytest ran no tests')
  print(report(rows, gap=gap))
  return proc.returncode


if __name__ == '__main__':
  # Flags only when run: pytest imports this module as its plugin, and the tests import it
  # beside launchers whose flags share these names.
  from absl import app
  from absl import flags
  flags.DEFINE_string('output', '/tmp/cpq_acme_test_cpu', 'Folder for the per-test rows (new).')
  flags.DEFINE_integer('workers', 2, 'pytest-xdist workers (0: one process), as `make test`.')
  flags.DEFINE_float('gap', 5.0, 'Report tests whose wall time exceeds their CPU by this much.')
  app.run(main)
