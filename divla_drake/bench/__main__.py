"""`python -m divla_drake.bench ...`: see divla_drake.bench.cli."""

import sys

from divla_drake.bench.cli import main

sys.exit(main())
