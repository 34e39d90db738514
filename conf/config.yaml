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
  - curriculum: "on"   # SPVT horizon curriculum (curriculum=off: final K throughout)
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

# ---- SPVT training (python -m spvt_rl.train); sizes are set by the presets ----------------------
train:
  epochs: 100              # supervised SPVT epochs (paper: 100)
  batch_size: 256          # supervised batch L (paper: 256)
  batches_per_epoch: null  # null: |S_0| // batch_size
  total_steps: 100000      # PPO + safety: environment steps (paper: 100k)
  frames_per_batch: 1000   # PPO: steps per update (paper: 1000)
  ppo_epochs: 20           # PPO: epochs per update (paper: 20)
  minibatch_size: 128      # PPO: minibatch (paper: 128)
  safety_batch_size: 32    # PPO: initial states per safety-loss minibatch (paper: 32)
  resume: false            # true: continue this config's checkpoint; or a checkpoint path
  spv: true                # after training, SPV of anchor and trained controller (same states)
  spv_seed: 2024           # SPV initial states: own seeded stream, disjoint from training states
loss:
  bounds: crown-ibp        # bound method inside the safety loss: ibp | crown-ibp | crown
  lambda_perf: 0.25        # lambda_1 (paper: 0.25)
  lambda_safety: 1.0       # lambda_2 (paper: 1.0)
  perf_target: expert      # imitation target: expert (task.expert_output) | anchor
adaptive:
  enabled: true            # false: plain uniform batches from S_0 (the ablation without ATD)
  s0_size: 30000           # |S_0| (paper: 30,000 training states)
  capacity: 4000           # |S_A| (paper: 4000)
  alpha: 1.0               # E-S weight w = exp(alpha * eta)
  p: 0.5                   # initial share of S_A in a batch (paper: 0.5)
  p_step: 0.05             # per-epoch move of p (paper: 0.05)
  p_min: 0.0
  p_max: 0.9
  perf_target: 2.0         # p rule target: imitation MSE above perf_target x the anchor's -> p down
  warmup_epochs: 1         # epochs that only fill S_A (batches all from S_0)
  hard_fraction: 0.1       # m: share of each batch's S_0 states offered to S_A
# ---- SPV verification (python -m spvt_rl.verify; also run_spv after training) --------------------
verify:
  n: 2000                  # i.i.d. initial states (paper: 2000)
  k_max: ${oc.select:task.verify.k_max,50}   # horizon K (carla_ref: 50)
  delta: 0.05              # confidence 1 - delta of the lower bounds
  initial_states: null     # .pt tensor [N, state_dim] in the task's user units (else sampled)
  controllers: []          # [anchor, name=path, path]; empty: the task's anchor
  image_eps: 0.0           # Assumption 1's L-inf epsilon: a number, or auto (assumption1.json)
  dtype: float64           # verification arithmetic
  chunk_size: 1000         # initial states per reach/falsify batch
  seed: ${seed}
  progress: true
  falsify:
    enabled: true
    samples: 8             # random latent sequences per state (half of them box corners)
    pgd_steps: 8           # signed-gradient refinements of the worst sequence
    step_size: 0.25        # per step, as a fraction of the latent bound
    search_dtype: float32  # witnesses are replayed in verify.dtype before they count
