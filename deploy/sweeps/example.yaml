# lcnav sweep deploy/sweeps/example.yaml [--workers N | --cluster tcp://HOST:PORT] [--out DIR]
#
# 2 parameters x 3 values (a grid of 9 settings) x 2 families x 200 scenarios x 3 modes
# = 10,800 episode runs. Every setting runs on the same 200 scenarios of each family
# (paired), and every scenario under the three modes.
name: example
search: grid                  # grid: every combination; random: `samples` draws
episodes: 200                 # scenarios per family and seed
seeds: [0]                    # scenario seeds: each one a different set of scenarios
perception: [truth]           # truth and/or estimated
modes: [noaf, af, af+sm]
chunk_episodes: 25            # scenarios per task
parameters:                   # navigator.FIELD or estimator.FIELD: a list of values
  navigator.k_p_1_s: [2.0, 4.0, 8.0]     # K_p of eq 9
  navigator.safety_p: [0.25, 0.5, 0.75]  # p of eq 18
# Scenario families (lcnav bench --family's: random, clutter, narrow, walls, movers,
# near-target, start-near, ackermann): `family` is the generator (default: the name),
# `generator` overrides its GeneratorParams.
families:
  - {name: random}
  - {name: clutter}
# navigator: {...}            # the base every setting changes (NavigatorParams fields)
# estimator: {...}            # EstimatorParams fields (estimated perception)
#
# Random search instead: `search: random`, `samples: 20`, `sample_seed: 0`, and a parameter
# as a range, e.g. `navigator.t_max_s: {low: 1.0, high: 6.0, log: true}`, or a list of
# choices.
