"""`python -m bench`: the suite's harness (bench/__init__.py says what it does and what it writes)."""

import sys

from bench import cli

if __name__ == "__main__":
    sys.exit(cli())
