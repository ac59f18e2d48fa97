"""`python -m cascade_torch.infer model=FILE input=PATH out=DIR`: run an exported model on depth recordings (the command line lives in `cli/infer.py`)."""
import sys

from .cli.infer import main

if __name__ == "__main__":
    sys.exit(main())
