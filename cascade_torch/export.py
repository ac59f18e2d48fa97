"""`python -m cascade_torch.export checkpoint=PATH out=FILE`: write one TorchScript file (the command line lives in `cli/export.py`)."""
import sys

from .cli.export import main

if __name__ == "__main__":
    sys.exit(main())
