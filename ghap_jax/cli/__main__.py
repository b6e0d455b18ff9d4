"""`python -m ghap_jax.cli ...` runs `ghap-jax ...`."""

import sys

from ghap_jax.cli import main

sys.exit(main())
