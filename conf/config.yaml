# spvt-rl primary config: every `python -m spvt_rl.<verb>` composes this file.
# Groups pick the task, generator, controller, bound method, trainer, logger and size preset;
# the sections below configure one stage each. Presets (smoke, quick, paper) override sizes.
defaults:
  - _self_
  - generator: mlp
  - controller: mlp
  - bounds: crown
  - trainer: supervised
  - logger: csv
  - task: lane        # after the groups a task may override (drone: generator=cnn, trainer=ppo)
  - preset: quick

seed: 0
device: cpu              # cpu | cuda | auto
home: ${oc.env:SPVT_HOME,'~/.cache/spvt-rl'}   # stage cache root

hydra:
  run:
    dir: outputs/${hydra:job.name}/${task.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${hydra:job.name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra:job.num}_${hydra:job.override_dirname}
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [task.reference_dir, verify.initial_states, home]
