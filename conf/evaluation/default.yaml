# The fixed test set (paper Sect. IV) and the out-of-distribution sweep (Fig. 8).
defaults:
  - base_evaluation        # the schema (rpf_torchrl.config.EvaluationConfig)
  - _self_

interval: 50000            # steps between evaluations during training
num_episodes: 100          # fixed test episodes, the same for every evaluation and seed
seed: 20200920             # seed of the test set; training seeds must differ (disjoint sets)
ood_speeds: [10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20]  # set speeds of all other vehicles (m/s)
cv_percentiles: [1, 10, 90, 99]  # percentiles of c_v of the chosen action that are reported
suggest_margin: 1.333       # suggested c_v^safe = margin x the in-distribution 99th percentile
