"""`python -m cascade_torch.evaluate checkpoint=PATH [overrides]`: score a trained model (Hydra) (the command line lives in `cli/evaluate.py`)."""
import sys

from .cli.evaluate import main

if __name__ == "__main__":
    sys.exit(main())
