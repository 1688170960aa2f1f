#!/usr/bin/env python3
"""Train PPO from the command line; `python scripts/train.py --help` lists every flag.

Also installed as the console script `ppo-jax-train`.
"""

import sys

from ppo_jax.cli import main

if __name__ == "__main__":
    sys.exit(main())
