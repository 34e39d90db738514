"""Cached pipeline artifacts: the stages a command builds once and reuses (`spvt_rl.stages`).

* `generator`: the perception generator (cGAN), its key, build, lookup and loading;
* `anchor`: the anchor controller (imitation or PPO);
* `assumption1`: the Assumption-1 inversion summary stored beside a generator;
* `training`: where SPVT training keeps its resumable checkpoints;
* `dataset`: the dataset stage (key, build through `spvt_rl.data.dataset`, load) and its
  run-directory summary;
* `trainer`: the trainer a config asks for (`build_trainer`);
* `models`: the generator, anchor and controllers a command works on (shipped, files or stages);
* `run_copy`: the summary files a stage command copies into its run directory.

Stage keys hash the stage's own config and its upstream stages' keys, so a cache built by an
earlier version of these modules keeps being reused. `publish_*` functions are the bodies of the
stage commands (`collect`, `fit_generator`, `invert`, `pretrain`): build or reuse the stage,
then copy its summary files into the run directory.
"""
