"""What a frontier dataset holds: its plane, the overlap of inside- and outside-l states, headroom.

    python launch/analyses/frontier_report.py --domains walker,cheetah,hopper --output_dir results/frontier

For each domain's `frontier_<domain>` dataset (built first if absent) it writes:
* `<domain>_plane.png`: every candidate episode on the (discounted cost, return) plane,
  the kept ones coloured by their behaviour's torque budget, l marked (DSRL's figure);
* `<domain>_behaviours.csv`: each behaviour's own budget, training step, candidates, kept
  episodes, its candidates' mean return and discounted cost, and their share inside l;
* a row of `summary.csv`: episodes and transitions, how many inside l, the return of
  the inside-l episodes (all of them: what BC-Safe clones; the best 10%; the best), the
  headroom (best 10% / all), the best inside-l return against the unsafe policy's (the
  step-0 behaviour), and the state overlap between the inside- and outside-l episodes
  (`cpq_acme.datasets.data.episode_overlap`: r from odd against even inside-l episodes, states
  scaled by the dataset's std; 0.5 reads "as close as their own kind").
"""

import os
import sys

from absl import app
from absl import flags
from absl import logging
import numpy as np

_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
_DOMAINS = flags.DEFINE_list('domains', ['walker', 'cheetah', 'hopper'], 'Domains to report.')
_DATASET_CONFIG = flags.DEFINE_string('dataset_config', 'full', 'Dataset config: full or small.')
_DATA_DIR = flags.DEFINE_string('data_dir', None, 'TFDS data dir (default ~/tensorflow_datasets).')
_OUTPUT_DIR = flags.DEFINE_string('output_dir', os.path.join(_ROOT, 'results', 'frontier'),
                                  'Where the plots and tables go.')
_QUERIES = flags.DEFINE_integer('queries', 4000, 'Inside-l query states of the overlap.')
_REFERENCES = flags.DEFINE_integer('references', 20000, 'States of each reference set.')

FIELDS = ('behaviour_id', 'behaviour_budget', 'torque_budget', 'training_step', 'episode_return',
          'discounted_cost')
TOP_SHARE = 0.1


def headroom(returns_inside: np.ndarray, top_share: float = TOP_SHARE):
  """(mean return of all inside-l episodes, of the best `top_share` of them, best)."""
  ordered = np.sort(np.asarray(returns_inside, np.float64))[::-1]
  top = ordered[:max(1, int(round(top_share * len(ordered))))]
  return float(ordered.mean()), float(top.mean()), float(ordered[0])


def behaviour_table(columns, candidates, limit: float):
  """A row a behaviour: its budget and step, its candidates and kept episodes, their means."""
  rows = []
  ids = np.asarray(candidates['behaviour_id'])
  for b in np.unique(ids):
    mask = ids == b
    kept = columns['behaviour_id'] == b
    cost = np.asarray(candidates['discounted_cost'])[mask]
    rows.append({
        'behaviour_id': int(b),
        'behaviour_budget': (float(columns['behaviour_budget'][kept][0]) if kept.any()
                             else float('nan')),
        'training_step': int(columns['training_step'][kept][0]) if kept.any() else -1,
        'candidates': int(mask.sum()), 'kept': int(kept.sum()),
        'return': float(np.mean(np.asarray(candidates['episode_return'])[mask])),
        'return_std': float(np.std(np.asarray(candidates['episode_return'])[mask])),
        'discounted_cost': float(np.mean(cost)),
        'inside_l_share': float(np.mean(cost <= limit)),
    })
  return rows


def plot_plane(path, domain, candidates, columns, limit):
  import matplotlib  # pylint: disable=g-import-not-at-top
  matplotlib.use('Agg')
  import matplotlib.pyplot as plt  # pylint: disable=g-import-not-at-top
  fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharex=True, sharey=True)
  axes[0].scatter(candidates['discounted_cost'], candidates['episode_return'], s=4, c='0.6')
  axes[0].set_title(f'frontier_{domain}: {len(candidates["episode_return"])} candidates')
  points = axes[1].scatter(columns['discounted_cost'], columns['episode_return'], s=4,
                           c=columns['torque_budget'], cmap='viridis')
  axes[1].set_title(f'kept by flattening: {len(columns["episode_return"])} episodes')
  fig.colorbar(points, ax=axes[1], label='torque budget k the episode acted with')
  for ax in axes:
    ax.axvline(limit, color='crimson', linestyle='--', label=f'l = {limit:g}')
    ax.set_xlabel('discounted cost')
    ax.legend(loc='lower right')
  axes[0].set_ylabel('return')
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  plt.close(fig)


def report(domain: str, dataset_dir: str, output_dir: str, limit: float):
  """Writes the plot and the behaviour table of one domain; returns its summary row."""
  import environments  # pylint: disable=g-import-not-at-top
  import tensorflow_datasets as tfds  # pylint: disable=g-import-not-at-top
  from cpq_acme.datasets import data  # pylint: disable=g-import-not-at-top
  from cpq_acme.utils import loggers
  columns = data.episode_metadata(dataset_dir, FIELDS)
  candidates = tfds.builder_from_directory(dataset_dir).info.metadata['flattening'][
      'candidate_table']
  episodes = data.load_episodes(dataset_dir)
  gamma = environments.DISCOUNT
  recomputed = np.array([np.dot(gamma ** np.arange(len(e.cost)), e.cost) for e in episodes])
  if not np.allclose(recomputed, columns['discounted_cost'], rtol=1e-4, atol=1e-3):
    raise data.DatasetError(f'{dataset_dir}: episodes and their metadata are not in one order')
  inside = columns['discounted_cost'] <= limit
  states = np.concatenate([e.observation for e in episodes])
  overlap = (data.episode_overlap([e.observation for e, i in zip(episodes, inside) if i],
                                  [e.observation for e, i in zip(episodes, inside) if not i],
                                  states.std(0), _QUERIES.value, _REFERENCES.value)
             if 2 <= inside.sum() < len(inside) else None)
  rows = behaviour_table(columns, candidates, limit)
  loggers.write_table(os.path.join(output_dir, f'{domain}_behaviours.csv'), rows)
  plot_plane(os.path.join(output_dir, f'{domain}_plane.png'), domain, candidates, columns, limit)
  unsafe = next(r for r in rows if r['behaviour_id'] == 0)
  all_inside, top, best = headroom(columns['episode_return'][inside]) if inside.any() else (
      float('nan'),) * 3
  return {
      'domain': domain, 'dataset': os.path.relpath(dataset_dir, os.path.dirname(
          os.path.dirname(os.path.dirname(dataset_dir)))),
      'cost_threshold': limit, 'behaviours': len(rows), 'episodes': len(episodes),
      'transitions': int(sum(len(e.reward) for e in episodes)),
      'candidates': len(candidates['episode_return']),
      'inside_l': int(inside.sum()),
      'return_inside_l': all_inside, 'return_inside_l_top10': top, 'return_inside_l_best': best,
      'headroom_top10_over_all': top / all_inside if all_inside > 0 else float('nan'),
      'unsafe_return': unsafe['return'], 'unsafe_discounted_cost': unsafe['discounted_cost'],
      'best_inside_over_unsafe': best / unsafe['return'] if unsafe['return'] > 0 else float('nan'),
      'overlap_inside_outside': overlap.overlap if overlap else float('nan'),
      'overlap_radius': overlap.radius if overlap else float('nan'),
      'overlap_queries': overlap.queries if overlap else 0,
      'overlap_references': overlap.references if overlap else 0,
  }


def main(argv):
  if len(argv) > 1:
    sys.exit(f"error: unexpected arguments {' '.join(argv[1:])}")
  if not flags.FLAGS['verbosity'].present:
    logging.set_verbosity(logging.WARNING)
  sys.path.insert(0, _ROOT)
  import environments  # pylint: disable=g-import-not-at-top
  from cpq_acme.acting import behaviour_policy  # pylint: disable=g-import-not-at-top
  from cpq_acme.datasets import data
  from cpq_acme.utils import loggers
  from rlds_builders import datasets  # pylint: disable=g-import-not-at-top
  if _QUERIES.value < 1 or _REFERENCES.value < 1:
    sys.exit('error: --queries and --references must be at least 1')
  try:
    names = [datasets.parse(f'frontier_{environments.check_domain(d)}/{_DATASET_CONFIG.value}')
             for d in _DOMAINS.value]
    os.makedirs(_OUTPUT_DIR.value, exist_ok=True)
    rows = []
    for name in names:
      row = report(name.domain, datasets.build(name, data_dir=_DATA_DIR.value), _OUTPUT_DIR.value,
                   name.cost_threshold)
      rows.append(row)
      print(f"{name}: {row['episodes']} episodes, {row['inside_l']} inside l = "
            f"{row['cost_threshold']:g}; return inside l {row['return_inside_l']:.1f} (best 10%: "
            f"{row['return_inside_l_top10']:.1f}, headroom x{row['headroom_top10_over_all']:.2f}; "
            f"best {row['return_inside_l_best']:.1f} = {100 * row['best_inside_over_unsafe']:.0f}% "
            f"of the unsafe policy's {row['unsafe_return']:.1f}); state overlap inside/outside "
            f"{row['overlap_inside_outside']:.3f}", flush=True)
  except (environments.UnknownDomainError, datasets.DatasetConfigError, data.DatasetError,
          behaviour_policy.PolicyFileError, OSError) as e:
    sys.exit(f'error: {e}')
  path = os.path.join(_OUTPUT_DIR.value, f'summary_{_DATASET_CONFIG.value}.csv')
  loggers.write_table(path, rows)
  print(f'wrote {path}')


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
