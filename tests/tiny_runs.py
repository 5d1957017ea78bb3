"""The overrides that shrink a training run to seconds (debug sizes, a few test episodes, logs every 100
steps), shared by the tests that train; each adds what it needs."""

TRAIN = [
    "training=debug",
    "evaluation.interval=200",
    "evaluation.num_episodes=6",
    "logger.progress_bar=false",
    "agent.target_update_interval=100",
    "logger.log_interval=100",
]
