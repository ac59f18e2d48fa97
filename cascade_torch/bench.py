"""`python -m cascade_torch.bench model=FILE | checkpoint=PATH`: time a model (the command line lives in `cli/bench.py`)."""
import sys

from .cli.bench import main

if __name__ == "__main__":
    sys.exit(main())
