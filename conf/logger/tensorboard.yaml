# TorchRL's TensorboardLogger (needs the tensorboard package).
defaults:
  - base_logger            # the schema (rpf_torchrl.config.LoggerConfig)
  - _self_

backend: tensorboard       # torchrl.record.loggers.TensorboardLogger
progress_bar: true         # tqdm bar with steps/s and the last evaluation's success rate
log_interval: 5000         # steps between train/ and time/ metrics
