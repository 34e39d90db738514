"""The bodies of the commands that other commands run too (the pipeline runs them all).

Each module holds one command's work as `run_<verb>(cfg, out_dir)`: it builds the objects from
the config and calls the layers (artifacts, trainers, verify, reports). The `python -m
spvt_rl.<verb>` entry points are Hydra wrappers around these functions.
"""
