"""`python -m lidarnav ...` runs the `lidarnav` command."""

import sys

from lidarnav.cli import main

if __name__ == "__main__":
    sys.exit(main())
