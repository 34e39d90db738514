# spvt-rl primary config: every `python -m spvt_rl.<verb>` composes this file.
# Groups pick the task, generator, controller, bound method, trainer, logger and size preset;
# the sections below configure one stage each. Presets (smoke, quick, paper) override sizes.
defaults:
  - spvt_schema          # spvt_rl/schema.py: the keys and types every file below may set
  - _self_
  - generator: additive   # the verification-friendly cGAN (mlp: the paper's; cnn: drone)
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
controllers: null        # evaluate: controllers to compare [anchor, name:path, path] (null: anchor)

hydra:
  run:
    dir: outputs/${hydra:job.name}/${task.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    # the sweeper resolves `dir` before any job runs, when the `${hydra:...}` resolver has no
    # HydraConfig yet: a plain node interpolation (`hydra.job.name`: train, verify, ...) works
    dir: multirun/${hydra.job.name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}   # e.g. 3_adaptive.p=0.5,loss.lambda_safety=1
  job:
    chdir: false
    config:
      override_dirname:          # job folder names: paths would nest folders, so they stay out
        exclude_keys: [task.reference_dir, verify.initial_states, verify.generator,
                       verify.controllers, controllers, evaluate.controllers, train.init,
                       train.resume, data.path, home]

# ---- image-state datasets (python -m spvt_rl.collect; a cached `dataset` stage) -----------------
data:
  source: render           # render (the task's MuJoCo camera) | folder (your images + states.csv)
  n: ${oc.select:task.data_n,20000}   # images to render (taxi, lane, drone 20,000; minicity 400);
                           # a folder source imports all rows of its states.csv
  path: null               # folder source: directory with states.csv and PNG / NPY images
  batch: 256               # frames per render call
  preview_states: 6        # preview.png rows (states) ...
  preview_omegas: 6        # ... and columns (perceptual environments omega)
  progress: true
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
  holdout: 2000            # finite-pool tasks (carla_ref): states never trained on (>= verify.n)
  init: null               # start from this controller checkpoint instead of the anchor
  stop_after: null         # stop after this many epochs/updates (resume later)
  threads: null            # torch CPU threads (null: torch's default)
  progress: true
loss:
  bounds: crown            # bound method inside the safety loss: crown | crown-ibp | ibp | alpha-crown
  lambda_perf: 0.25        # lambda_1 (paper: 0.25)
  lambda_safety: 1.0       # lambda_2 (paper: 1.0)
  perf_target: anchor      # L_perf's target: anchor (the paper: keep the anchor's behaviour) |
                           # expert (task.expert_output)
  perf_images: auto        # L_perf's images: generator (g(z, s), fresh z) | dataset (the true
                           # (image, state) pairs the anchor imitated; needs the task's dataset) |
                           # auto: dataset where the task has a camera or data.source=folder
  bound_options:           # extra compute_bounds options inside the loss
    crown_max_neurons: ${oc.select:task.crown_max_neurons,null}   # the task's cap (drone: 16)
    intersect_intermediate: false   # the loss keeps plain CROWN intermediates: 15% cheaper with
                                    # backward on carla_ref (tools/bench_safety_loss.py)
    smooth_s_shaped: false          # the classic tanh relaxation (the API's default is the
                                    # smooth one): the shipped checkpoints were trained with it
  skip_saturated: true     # no more bound passes once a sample's action box is [-1, 1] (speed)
  coupled_step: true       # bicycle tasks: bound the heading update with the steering it gets
                           # (false: the action box alone, the paper's recipe); see verify
  project_latent: false    # generator=additive only: keep the controller's first layer orthogonal to
                           # g's latent directions (projected gradient), so its action cannot move
                           # with z on generated images and CROWN proves it (spvt_rl.models.nuisance)
adaptive:
  enabled: true            # false: plain uniform batches from S_0 (the ablation without ATD)
  s0_size: 30000           # |S_0| (paper: 30,000 training states)
  capacity: 4000           # |S_A| (paper: 4000)
  alpha: 1.0               # E-S weight w = exp(alpha * eta)
  p: 0.5                   # initial share of S_A in a batch (paper: 0.5)
  p_step: 0.05             # per-epoch move of p (paper: 0.05)
  p_min: 0.0
  p_max: 0.9
  perf_target: 2.0         # p rule: L_perf above perf_target x the anchor's L_perf -> p down
  perf_floor: 1.0e-3       # ... but never a target below this MSE
  warmup_epochs: 1         # epochs that only fill S_A (batches all from S_0)
  hard_fraction: 0.1       # m: share of each batch's S_0 states offered to S_A
# ---- SPV verification (python -m spvt_rl.verify; also run_spv after training) --------------------
verify:
  n: 2000                  # i.i.d. initial states (paper: 2000)
  k_max: ${oc.select:task.verify.k_max,50}   # horizon K (carla_ref: 50)
  delta: 0.05              # confidence 1 - delta of the lower bounds
  initial_states: null     # .pt tensor [N, state_dim] in the task's user units | heldout: the
                           # first n states training holds out of a finite pool (carla_ref;
                           # train.spv_seed, train.holdout) | null: n seeded draws
  controllers: []          # [anchor, name=path, path]; empty: the task's anchor
  generator: null          # a generator checkpoint (fit_generator's generator.pt); null: the
                           # task's own or the cached fit_generator stage
  image_eps: 0.0           # Assumption 1's L-inf epsilon: a number, or auto (assumption1.json)
  coupled_step: true       # bicycle tasks: the bound pass also bounds a + psi / k, so the step
                           # keeps the steering's correction of the heading (spvt_rl.tasks.coupling);
                           # false: next box from the action box alone (the paper's recipe)
  split_widths: null       # state-box splitting: widest piece per state variable (SI units, null
                           # = never cut it), e.g. [null, 0.002] cuts carla_ref's heading into
                           # 2 mrad pieces; null: no splitting (spvt_rl.verify.split)
  max_pieces: 32           # at most this many pieces per box and step
  skip_decided: true       # a state the dynamics-only reach verifies for all K steps (safe under
                           # any action) counts K without a controller reach (sound, faster)
  skip_saturated: null     # a state whose action box is the whole range [-1, 1] counts its
                           # remaining steps from the dynamics-only reach (sound; far faster
                           # where bounds saturate: carla_ref, generator=diffusion); null: on
                           # unless split_widths is set (true with split_widths is an error)
  dtype: float64           # verification arithmetic
  chunk_size: 250          # initial states per reach/falsify batch (caps memory)
  seed: ${seed}
  progress: true
  threads: null            # torch.set_num_threads for this command (null: torch's default)
  workers: auto            # processes sharing the reach chunks (auto: one per torch thread on a
                           # CPU, each with one thread: ~1.4x faster on 2 cores; 1 on a GPU)
  falsify:
    enabled: true
    samples: 8             # random latent sequences per state (half of them box corners)
    pgd_steps: 8           # signed-gradient refinements of the worst sequence
    step_size: 0.25        # per step, as a fraction of the latent bound
    pgd_fraction: 0.25     # refine only this share of states: those closest to failing
    search_dtype: float32  # witnesses are replayed in verify.dtype before they count
    chunk_size: 1000       # initial states per search batch (bigger batches run faster)
# ---- perception generator (python -m spvt_rl.fit_generator): the cGAN recipe of the paper --------
gan:
  epochs: 100              # paper: 100
  min_steps: 0             # at least this many updates (few-shot data: more epochs)
  batch_size: 128          # paper: 128
  lr: 7.0e-4               # paper: 7e-4 -> 5e-5, cosine
  lr_min: 5.0e-5
  beta1: 0.5
  beta2: 0.999
  l1_weight: 10.0          # L1 between g(s, E(o, s)) and the real image o (paper: 10)
  adv_weight: 1.0          # adversarial weight (paper: 1.0)
  ortho_weight: 1.0e-4     # orthogonal regularisation of the generator (paper: 1e-4)
  latent_reg_weight: 1.0   # |E(g(s, z), s) - z| keeps g using z (0 disables)
  latent_range_weight: ${oc.select:generator.gan.latent_range_weight,0.0}   # generator=additive: x the
                           # mean pixel range of W z over the latent box (minicity: 1)
                           # (a verifier carries that range through the controller; 0: off)
  prior_weight: 5.0        # sliced-Wasserstein match of the codes E(o, s) to U(latent box)
  prior_projections: 16
  loss: bce                # bce (non-saturating) | hinge
  reconstruction: encoder  # encoder: L1 on g(s, E(o, s)), small Assumption-1 epsilon;
                           # random_z: the authors' recipe, g nearly ignores z (boundable loop)
  disc_channels: 16        # discriminator / encoder conv trunk width
  disc_hidden: 256
  heldout_fraction: 0.1    # held-out share of the dataset (metrics, PNG, Assumption 1)
  max_train: null          # cap on training images (null: all)
  finetune_from: ${oc.select:task.generator_finetune_from,null}   # minicity: lane
  preview_states: 8        # PNG rows (held-out states)
  preview_samples: 6       # generated images per state (random z)
  threads: null            # torch CPU threads while this stage trains (null: torch's default)
  progress: true
# ---- Assumption 1 check (python -m spvt_rl.invert) ------------------------------------------------
invert:
  latent_dims: null        # null: the generator's; e.g. [2,4,6,8,10,16,32,64] trains one per size
  restarts: 8              # projected-Adam starts per image (one from the encoder when enabled)
  steps: 300
  lr: 0.05
  encoder_init: true       # first start at the cGAN encoder's E(o, s)
  max_images: 1000         # held-out images inverted (null: all)
  chunk: 8192              # (image, start) pairs optimised at once
  threads: null            # torch CPU threads while this stage trains (null: torch's default)
  progress: true
# ---- environment observations for RL anchors (the TorchRL SPVTEnv) -------------------------------
env:
  obs: camera              # camera (true h(s, omega)) | generator (g(z, s), fresh z per step)
# ---- anchor controller (python -m spvt_rl.pretrain) -----------------------------------------------
pretrain:
  method: auto             # auto: imitation when the task has an expert, else ppo
  n: 30000                 # (true image, expert action) pairs (paper: 30,000); not with finetune_from
  epochs: 200              # paper: 200
  batch_size: 256          # paper: 256
  lr: 5.0e-4               # paper: 5e-4
  weight_decay: 0.0
  val_fraction: 0.1
  finetune_from: ${oc.select:task.generator_finetune_from,null}   # minicity: start from lane's anchor
  project_latent: false    # generator=additive only: imitation with the first layer kept orthogonal
                           # to the generator's latent directions (a latent-invariant controller)
  latent_width_weight: ${oc.select:generator.anchor.latent_width_weight,0.0}
                           # generator=additive only: imitation MSE + this x the first layer's
                           # pre-activation width over the latent box (soft invariance; 0: off;
                           # additive: 0.03, from the generator's `anchor` recipe)
  rollout_episodes: 20     # closed-loop summary on the true camera
  rollout_steps: 200
  threads: null            # torch CPU threads while this stage trains (null: torch's default)
  progress: true
  ppo:                     # drone (paper appendix table)
    obs: ${env.obs}        # camera | generator (g with fresh z per step)
    init: auto             # auto: hover where the task has a hover law (drone), else default;
                           # hover: start at the task's hover output (small last layer);
                           # default: the layers' usual random initialisation
    num_envs: 8
    lr: 3.0e-4
    warmup_frames: 3000    # linear learning-rate warm-up over the first frames
    frames_per_batch: 2000
    minibatch_size: 128
    epochs: 80
    total_frames: 200000
    clip_epsilon: 0.2
    gae_lambda: 0.95
    gamma: 0.99
    entropy_coeff: 1.0e-3
    critic_coeff: 0.5
    init_scale: 0.3        # initial exploration std (learned, state-independent)
    max_grad_norm: 0.5
    critic_hidden: [256, 256]
# ---- empirical performance (python -m spvt_rl.evaluate) ------------------------------------------
evaluate:
  episodes: 100            # random initial states, the same for every controller (paper: 100)
  steps: 200               # steps per episode (paper: 200)
  seed_offset: 7000        # evaluation states: own seeded stream (seed + offset)
  obs: camera              # camera (true h(s, omega)) | generator (tasks without a camera)
  examples: 4              # trajectories per controller in eval_trajectories.png
  controllers: []          # used when the top-level `controllers` is null
  progress: true
# ---- the whole pipeline (python -m spvt_rl.pipeline) ------------------------------------------
pipeline:
  invert: true             # run the Assumption-1 stage (held-out latent inversion)
# ---- the paper's comparison (python -m spvt_rl.compare) ------------------------------------
compare:
  methods:                 # name: overrides on this run's config; each trains from the same
                           # anchor, then all are verified and evaluated together with it
    spvt: []
    sac_rcbf: [trainer=sac_rcbf]       # baselines: conf/trainer/<name>.yaml says what differs
    respo: [trainer=respo]             # from the original method
    vsrl: [trainer=vsrl]               # (the drone: VSRL reports that it cannot run)
    spvt_no_atd: [adaptive.enabled=false]   # ablations: without the adaptive set S_A ...
    spvt_no_curriculum: [curriculum=off]    # ... and with the final K from the first epoch
    # the diffusion-generator ablation is opt-in: its bound through 4 denoising MLPs costs about
    # 1-2 min per step at N = 200 on 2 cores (README); add it with
    # '+compare.methods.spvt_diffusion=["generator=diffusion","pretrain.latent_width_weight=0"]'
  only: null               # a list of method names to run (null: every method above)
  table_ks: ${oc.select:task.compare_table_ks,[5,10,15,20]}   # horizons of the table (taxi:
                           # its own); verify runs to K = max(these, verify.k_max)
