"""`python -m cascade_torch.train +exp=NAME [overrides]`: train a cascade (Hydra) (the command line lives in `cli/train.py`)."""
import sys

from .cli.train import main

if __name__ == "__main__":
    sys.exit(main())
