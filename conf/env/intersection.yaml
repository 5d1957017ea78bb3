# The intersection simulator. Every field of rpf_torchrl.envs.IntersectionConfig keeps the
# paper's default (documented there, one line each); override any of them here or on the
# command line, e.g. env.ood_speed=15.
defaults:
  - base_env               # the schema (rpf_torchrl.envs.IntersectionConfig)
  - _self_
