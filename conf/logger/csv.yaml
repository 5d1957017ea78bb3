# TorchRL's CSVLogger, one file per metric under the run folder.
defaults:
  - base_logger            # the schema (rpf_torchrl.config.LoggerConfig)
  - _self_

backend: csv               # torchrl.record.loggers.CSVLogger
progress_bar: true         # tqdm bar with steps/s and the last evaluation's success rate
log_interval: 5000         # steps between train/ and time/ metrics
