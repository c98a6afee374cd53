# Root config: the schema (crowdexp.config.RunConfig) types every key; groups hold values only.
# scenario, perception, frame, dynamics and reward options are the registered classes
# (crowdexp.registry) plus the YAML presets of conf/<group>/.
defaults:
  - run_schema
  - _self_
  - ppo: reference
  - scenario: circle12
  - perception: agents
  - frame: egocentric
  - dynamics: polar_vel
  - reward: default
  - model: deepsets
  - override hydra/help: crowdexp_train
  - override hydra/launcher: crowdexp_joblib

hydra:
  callbacks:  # a failed job of a submitit launcher names its log (crowdexp.commands.cluster.SubmititLogs)
    submitit_logs:
      _target_: crowdexp.commands.cluster.SubmititLogs
  job:
    name: train
    chdir: false
  run:
    dir: ${crowdexp.run_dir:}  # crowdexp.runs.identity.run_directory: <out_root>/<label>/seed<k>-<fingerprint>
  sweep:
    dir: ${out_root}
    subdir: ${crowdexp.run_subdir:}
