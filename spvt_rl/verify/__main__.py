"""`python -m spvt_rl.verify task=carla_ref ...`: thin Hydra entry (logic in command.py)."""

from spvt_rl.config import hydra_command
from spvt_rl.verify import command

main = hydra_command(command.run, job_name="verify")

if __name__ == "__main__":
    main()
