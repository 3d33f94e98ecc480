import sys

from sacla_jax.cli import main

sys.exit(main())
