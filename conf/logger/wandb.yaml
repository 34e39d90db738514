# TorchRL WandbLogger. offline: auto -> offline unless WANDB_API_KEY is set; files in the run dir.
backend: wandb
project: spvt-rl
offline: auto
