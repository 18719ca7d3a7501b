"""Experiments: the run API every launcher calls, and the training loops beneath it.

    from cpq_acme import experiments
    outcomes = experiments.run(experiments.RunConfig(agent='cpq', domain='walker'))

`RunConfig` (config.py) describes one offline run; `run` (run_experiment.py) trains and
evaluates it; `agent_config` is the agent config it trains with; `final_line` its last
report. `offline_training` and `online_training` are the loops (learner steps,
evaluations, logs, checkpoints) of the offline agents and of SAC's behaviour training.
"""

from cpq_acme.experiments.config import RunConfig
from cpq_acme.experiments.run_experiment import RunMismatchError
from cpq_acme.experiments.run_experiment import agent_config
from cpq_acme.experiments.run_experiment import final_line
from cpq_acme.experiments.run_experiment import normalised_scores
from cpq_acme.experiments.run_experiment import run
from cpq_acme.experiments.run_experiment import threshold_lines
from cpq_acme.experiments.thresholds import split_evaluations
from cpq_acme.experiments.thresholds import threshold_workdir
