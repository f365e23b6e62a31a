"""``python -m aed_rl.cli``: the ``aed-rl`` console script (``torchrun ... -m aed_rl.cli train ...``)."""
import sys

from aed_rl.cli import main

if __name__ == "__main__":
    sys.exit(main())
