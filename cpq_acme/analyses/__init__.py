"""The analyses of saved runs, the library half of `launch/analyses/` (the command lines).

Above the agents in the layering: modules here read runs through `cpq_acme.agents.saved_runs`
and reach agent-specific code through `cpq_acme.agents.registry`; no agent imports them, and
nothing here imports `launch/`.
"""
