"""``python -m fourdvla.cli``, as accelerate and torchrun launch the trainer."""

import sys

from fourdvla.cli import main

if __name__ == "__main__":
    sys.exit(main())
